"""Loading a batch of 256 pairs × 64 steps: pplkit.load in RAM and lazily against numpy, h5py and Minari.

Builds a synthetic Meta-World-sized dataset (obs 39, act 4; 200 episodes × 500 steps,
20,000 segments of 64, 10,000 sparse pairs; ``--quick``: 50 episodes, 5,000 segments),
exports it with ``pplkit export hdf5`` (plain and gzip; ``minari`` when installed), then
times one batch (median of ``--reps``), warm page cache unless said:

* numpy fancy indexing of in-RAM arrays (the reference: obs, actions, rewards of both sides);
* ``pplkit.load(path).sample`` in RAM, and ``pplkit.load(path, lazy=True).sample`` from disk:
  every batch key (policy labels included), and ``fields=("obs", "act", "rew")`` (the
  reference's arrays); the lazy mode memory-maps the uncompressed file;
* the same lazy batch from the gzip export (HDF5 path: windows in file order, chunk cache);
* one h5py slice per segment and array (the naive on-disk reader);
* Minari ``iterate_episodes`` of the segments' episodes + slicing (Minari reads whole episodes);
* cold page cache: the file's pages dropped (``posix_fadvise(DONTNEED)``) before each lazy
  batch; MB/s of batch data against the disk's sequential read of the same file, cold, in
  this run;
* ``ds.torch_loader(256)`` over the lazy dataset with 0, 1 and 2 DataLoader workers: batches/s.

Images (``--images-only`` runs just this part, ``--no-images`` skips it): a second synthetic
dataset with a 64 × 64 frame of every step (``--image-episodes`` × 500 steps, smooth synthetic
pictures: a gradient and a moving square, gzip-compressible like renders, not noise), written
as an images file and carried by ``export hdf5 --images``; a batch of
:data:`B_IMAGES` pairs × 64 steps (2·32·64 frames, 48 MiB) timed against numpy fancy indexing
of the same frames in RAM: ``sample(fields=("image",))`` in RAM and lazily (one gzip chunk per
frame, decoded per batch: pread + zlib, and the same through HDF5's chunk reads), every key
in both modes, and one h5py slice per segment of the frames (the naive reader). Bytes per frame on disk are printed too.

Bars (benchmarks/README.md, "Speed bars"): in-RAM ``sample`` within 3× of numpy; lazy
``sample`` (every key) within 3× of numpy and never slower than one h5py slice per segment;
2 workers faster than 1; ≥ 20× faster than Minari. Also reported: the resident memory each
mode adds.

    python -m benchmarks.bench_load [--quick]
"""

from __future__ import annotations

import argparse
import gc
import os
import statistics
import sys
import tempfile
import time
import warnings
from collections.abc import Callable
from pathlib import Path

import numpy as np

B, L = 256, 64
B_IMAGES, SIZE = 32, 64


def rss_mb() -> float:
    """Resident memory of this process in MiB."""
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20


def pair_rows(rng: np.random.Generator, step_index: np.ndarray, pair_a: np.ndarray, pair_b: np.ndarray,
              batch: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The reference reader's indices: ``batch`` random pairs and the (batch, L) step rows of their a and b segments."""
    p = rng.integers(0, len(pair_a), size=batch)
    return p, step_index[pair_a[p]][:, None] + np.arange(L), step_index[pair_b[p]][:, None] + np.arange(L)


def timeit(fn: Callable[[], object], reps: int) -> float:
    """Median seconds of ``fn`` over ``reps`` runs after one warm-up."""
    fn()
    times = []
    for _ in range(reps):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return statistics.median(times)


def build(folder: Path, episodes: int, segments: int) -> tuple[Path, object, object]:
    """Synthetic rollouts + labels written and exported; returns (dataset path, rollouts, labels)."""
    from pplkit.export import export_hdf5
    from pplkit.export.config import ExportConfig
    from pplkit.storage.labels import write_labels
    from pplkit.storage.rollouts import write_rollouts
    from tests.fixtures_dataset import synthetic_labels, synthetic_rollouts

    r = synthetic_rollouts("button-press-v3", lengths=(500,) * episodes, seed=0)
    rsha = write_rollouts(folder / "rollouts.h5", r)
    provenance = {"rollouts": {"path": str(folder / "rollouts.h5"), "content_sha256": rsha}}
    lb = synthetic_labels(r, length=L, n_segments=segments, pairing="sparse", provenance=provenance)
    write_labels(folder / "labels.h5", lb)
    export_hdf5(ExportConfig(), folder / "labels.h5", folder / "dataset.h5")
    return folder / "dataset.h5", r, lb


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--quick", action="store_true", help="50 episodes and 5,000 segments instead of 200 and 20,000")
    parser.add_argument("--reps", type=int, default=30)
    parser.add_argument("--cold-reps", type=int, default=10)
    parser.add_argument("--loader-batches", type=int, default=40)
    parser.add_argument("--loader-rounds", type=int, default=5)
    parser.add_argument("--images-only", action="store_true", help="only the image batches")
    parser.add_argument("--no-images", action="store_true", help="skip the image batches")
    parser.add_argument("--image-episodes", type=int, default=None, help="episodes of 500 steps with frames (default 20; --quick 8)")
    args = parser.parse_args()
    episodes, segments = (50, 5_000) if args.quick else (200, 20_000)
    if args.images_only:
        return images_bench(args)

    import h5py

    import pplkit

    with tempfile.TemporaryDirectory(prefix="bench_load_") as tmp:
        folder = Path(tmp)
        t0 = time.perf_counter()
        path, r, lb = build(folder, episodes, segments)
        from pplkit.export import export_hdf5
        from pplkit.export.config import ExportConfig

        gz_path = folder / "dataset-gzip.h5"
        export_hdf5(ExportConfig(compression="gzip"), folder / "labels.h5", gz_path)
        print(f"dataset: {episodes} episodes × 500 steps, {segments} segments of {L}, {lb.n_pairs} pairs, "
              f"obs {r.observations.shape[1]}, act {r.actions.shape[1]}; file {path.stat().st_size / 2**20:.0f} MiB, "
              f"gzip {gz_path.stat().st_size / 2**20:.0f} MiB (built in {time.perf_counter() - t0:.1f} s)")
        rng = np.random.default_rng(0)
        step_index, pair_a, pair_b = lb.segment_step_index, lb.pair_a, lb.pair_b
        obs, act, rew = r.observations, r.actions, r.rewards

        def numpy_batch() -> object:
            p, ra, rb = pair_rows(rng, step_index, pair_a, pair_b, B)
            return obs[ra], obs[rb], act[ra], act[rb], rew[ra], rew[rb], lb.label[p]

        gc.collect()
        base = rss_mb()
        lazy = pplkit.load(path, lazy=True)
        lazy.sample(B, 0)
        lazy_mb = rss_mb() - base
        ram = pplkit.load(path)
        ram_mb = rss_mb() - base - lazy_mb
        lazy_gz = pplkit.load(gz_path, lazy=True)
        three = ("obs", "act", "rew")

        rows = {}
        rows["numpy fancy indexing, in RAM (reference)"] = timeit(numpy_batch, args.reps)
        rows["pplkit.load(path).sample, in RAM"] = timeit(lambda: ram.sample(B, rng), args.reps)
        rows["pplkit lazy sample, every key"] = timeit(lambda: lazy.sample(B, rng), args.reps)
        rows["pplkit lazy sample, obs/act/rew"] = timeit(lambda: lazy.sample(B, rng, fields=three), args.reps)
        rows["pplkit lazy sample, gzip file, every key"] = timeit(lambda: lazy_gz.sample(B, rng), max(5, args.reps // 3))

        rows["pplkit lazy sample, gzip file, obs/act/rew"] = timeit(lambda: lazy_gz.sample(B, rng, fields=three),
                                                                   max(5, args.reps // 3))
        for label, file in (("", path), (", gzip file", gz_path)):
            with h5py.File(file, "r") as f:
                d_obs, d_act, d_rew = f["steps/observations"], f["steps/actions"], f["steps/rewards"]

                def h5py_per_segment(d_obs: object = d_obs, d_act: object = d_act, d_rew: object = d_rew) -> object:
                    p = rng.integers(0, len(pair_a), size=B)
                    starts = step_index[np.concatenate([pair_a[p], pair_b[p]])]
                    return [(d_obs[s:s + L], d_act[s:s + L], d_rew[s:s + L]) for s in starts.tolist()]

                rows[f"h5py, one slice per segment{label}, obs/act/rew"] = timeit(h5py_per_segment, max(5, args.reps // 3))

        minari_note = None
        try:
            import minari  # noqa: F401
        except ImportError:
            minari_note = "minari is not installed (pip install 'pplkit[minari]'): Minari row skipped"
        if minari_note is None:
            from pplkit.export import export_minari
            from pplkit.export.config import ExportConfig

            root = folder / "minari"
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                export_minari(ExportConfig(), folder / "labels.h5", "bench/load-v0", root=root)
                os.environ["MINARI_DATASETS_PATH"] = str(root)
                mds = minari.load_dataset("bench/load-v0")
            seg_episode, seg_start = lb.segment_episode, lb.segment_start

            def minari_batch() -> object:
                p = rng.integers(0, len(pair_a), size=B)
                segs = np.concatenate([pair_a[p], pair_b[p]])
                out = []
                for ep, k in zip(mds.iterate_episodes(seg_episode[segs].tolist()), segs.tolist()):
                    s = int(seg_start[k])
                    out.append((ep.observations[s:s + L], ep.actions[s:s + L], ep.rewards[s:s + L]))
                return out

            rows["Minari iterate_episodes + slicing"] = timeit(minari_batch, 5)

        ref = rows["numpy fancy indexing, in RAM (reference)"]
        print(f"\nbatch of {B} pairs × {L} steps, warm page cache (median of {args.reps} runs; gzip, h5py of "
              f"{max(5, args.reps // 3)}, minari of 5)")
        print(f"{'reader':<44} {'ms / batch':>11} {'× numpy':>9}")
        for name, seconds in rows.items():
            print(f"{name:<44} {seconds * 1e3:>11.2f} {seconds / ref:>9.2f}")
        if minari_note:
            print(f"{'Minari iterate_episodes + slicing':<44} {'—':>11} {'—':>9}   ({minari_note})")
        print(f"lazy arrays memory-mapped: {len(lazy.mapped_arrays)} of the on-disk arrays "
              f"({', '.join(sorted(lazy.mapped_arrays))}); gzip file: {len(lazy_gz.mapped_arrays)}")

        payload = sum(v.nbytes for v in lazy.sample(B, 1).values())
        lazy_s = rows["pplkit lazy sample, every key"]
        print(f"\nlazy mode: {payload / 2**20:.1f} MiB of batch arrays per batch, {payload / lazy_s / 2**20:.0f} MiB/s warm; "
              f"resident memory added: lazy {lazy_mb:.0f} MiB, in RAM {ram_mb:.0f} MiB "
              f"(file {path.stat().st_size / 2**20:.0f} MiB)")

        cold_s, seq_mb_s = cold_cache(path, args.cold_reps)
        print(f"cold page cache (file dropped before each batch, median of {args.cold_reps}): lazy sample every key "
              f"{cold_s * 1e3:.1f} ms = {payload / cold_s / 2**20:.0f} MiB/s of batch data; the disk reads the same file "
              f"sequentially at {seq_mb_s:.0f} MiB/s cold ({payload / cold_s / 2**20 / seq_mb_s:.2f}× of it)")

        worker_rates = loader_rates(lazy, args.loader_batches, args.loader_rounds)
        gz_rates = loader_rates(lazy_gz, max(4, args.loader_batches // 5), args.loader_rounds)
        print(f"\nds.torch_loader({B}), batches/s (median of {args.loader_rounds} alternating rounds; {os.cpu_count()} cores):")
        print(f"{'file':<28}" + "".join(f"{f'{n} worker(s)':>13}" for n in worker_rates) + f"{'2 vs 1':>9}")
        for name, rates in (("plain (memory-mapped)", worker_rates), ("gzip (HDF5 reads)", gz_rates)):
            print(f"{name:<28}" + "".join(f"{v:>13.1f}" for v in rates.values()) + f"{rates[2] / rates[1]:>8.2f}×")

        ok = True

        def bar(text: str, met: bool) -> None:
            nonlocal ok
            print(f"bar: {text} — {'met' if met else 'NOT met'}")
            ok &= met

        print()
        ratio = rows["pplkit.load(path).sample, in RAM"] / ref
        bar(f"in-RAM sample within 3× of numpy: {ratio:.2f}×", ratio <= 3)
        lazy_ratio = lazy_s / ref
        bar(f"lazy sample (every key) within 3× of numpy: {lazy_ratio:.2f}×", lazy_ratio <= 3)
        naive = rows["h5py, one slice per segment, obs/act/rew"]
        same = rows["pplkit lazy sample, obs/act/rew"]
        naive_gz = rows["h5py, one slice per segment, gzip file, obs/act/rew"]
        same_gz = rows["pplkit lazy sample, gzip file, obs/act/rew"]
        bar(f"lazy never slower than one h5py slice per segment (same file, same arrays): plain {naive / same:.1f}× faster "
            f"(every key {naive / lazy_s:.1f}×), gzip {naive_gz / same_gz:.1f}× faster", same <= naive and same_gz <= naive_gz)
        bar(f"2 DataLoader workers faster than 1: plain file {worker_rates[2] / worker_rates[1]:.2f}×, gzip file "
            f"{gz_rates[2] / gz_rates[1]:.2f}×", worker_rates[2] > worker_rates[1] and gz_rates[2] > gz_rates[1])
        if "Minari iterate_episodes + slicing" in rows:
            speedup = rows["Minari iterate_episodes + slicing"] / rows["pplkit.load(path).sample, in RAM"]
            lazy_speedup = rows["Minari iterate_episodes + slicing"] / lazy_s
            bar(f"≥ 20× faster than Minari: in RAM {speedup:.0f}×, lazy {lazy_speedup:.0f}×", speedup >= 20)
        else:
            print(f"bar: ≥ 20× faster than Minari — not measured ({minari_note})")
        lazy.close()
        lazy_gz.close()
    if not args.no_images:
        print()
        ok &= images_bench(args) == 0
    return 0 if ok else 1


def interleaved(fns: dict[str, Callable[[], object]], reps: int) -> dict[str, float]:
    """Median seconds of each function over ``reps`` rounds that call each once, in turn (after a warm-up round)."""
    times: dict[str, list[float]] = {name: [] for name in fns}
    for r in range(reps + 1):
        for name, fn in fns.items():
            t = time.perf_counter()
            fn()
            if r:
                times[name].append(time.perf_counter() - t)
    return {name: statistics.median(v) for name, v in times.items()}


def synthetic_frames(T: int, size: int = SIZE, block: int = 1024) -> object:
    """An array source of ``T`` smooth ``(size, size, 3)`` uint8 frames: a gradient and a square that moves with t."""
    from pplkit.storage.h5 import ArraySource

    y, x = np.mgrid[0:size, 0:size]
    background = np.stack([x * 255 // size, y * 255 // size, np.full_like(x, 96)], axis=-1).astype(np.uint8)

    def blocks() -> object:
        for lo in range(0, T, block):
            n = min(block, T - lo)
            out = np.repeat(background[None], n, axis=0)
            for i in range(n):
                t = lo + i
                cy, cx = (t * 3) % (size - 12), (t * 7) % (size - 12)
                out[i, cy:cy + 12, cx:cx + 12] = (255, (t * 5) % 256, 32)
            yield out

    return ArraySource((T, size, size, 3), np.uint8, blocks)


def images_bench(args: argparse.Namespace) -> int:
    """The image part of the benchmark (see the module docstring); returns 0."""
    import h5py

    import pplkit
    from pplkit.export import export_hdf5
    from pplkit.export.config import ExportConfig
    from pplkit.storage.images import Frames, write_images
    from pplkit.storage.labels import write_labels
    from pplkit.storage.rollouts import write_rollouts
    from tests.fixtures_dataset import synthetic_labels, synthetic_rollouts

    episodes = args.image_episodes or (8 if args.quick else 20)
    segments = episodes * 100
    with tempfile.TemporaryDirectory(prefix="bench_load_images_") as tmp:
        folder = Path(tmp)
        t0 = time.perf_counter()
        r = synthetic_rollouts("button-press-v3", lengths=(500,) * episodes, seed=0)
        rsha = write_rollouts(folder / "rollouts.h5", r)
        provenance = {"rollouts": {"path": str(folder / "rollouts.h5"), "content_sha256": rsha}}
        lb = synthetic_labels(r, length=L, n_segments=segments, pairing="sparse", provenance=provenance)
        write_labels(folder / "labels.h5", lb)
        T = r.n_steps
        frames = Frames(synthetic_frames(T), np.arange(T, dtype=np.int64),
                        {"size": SIZE, "camera": "synthetic", "fast": True, "backend": "none", "mujoco_version": ""},
                        {"path": str(folder / "rollouts.h5"), "content_sha256": rsha, "n_steps": T,
                         "n_episodes": r.n_episodes})
        write_images(folder / "images.h5", frames)
        path = folder / "dataset.h5"
        export_hdf5(ExportConfig(), folder / "labels.h5", path, images=folder / "images.h5")
        with h5py.File(path, "r") as f:
            frame_bytes = f["frames/image"].id.get_storage_size() / T
            in_ram = f["frames/image"][()]  # the reference's frames, in RAM
        print(f"images: {episodes} episodes × 500 steps with a {SIZE}×{SIZE} frame each ({T} frames, "
              f"{in_ram.nbytes / 2**20:.0f} MiB decoded), {segments} segments of {L}, {lb.n_pairs} pairs; "
              f"frames/image on disk {frame_bytes:.0f} bytes/frame (gzip, one frame per chunk; raw {SIZE * SIZE * 3}); "
              f"built in {time.perf_counter() - t0:.1f} s")
        rng = np.random.default_rng(0)
        step_index, pair_a, pair_b = lb.segment_step_index, lb.pair_a, lb.pair_b

        def numpy_batch() -> object:
            _, ra, rb = pair_rows(rng, step_index, pair_a, pair_b, B_IMAGES)
            return in_ram[ra], in_ram[rb]

        gc.collect()
        base = rss_mb()
        lazy = pplkit.load(path, lazy=True)
        lazy.sample(B_IMAGES, 0)
        lazy_mb = rss_mb() - base
        ram = pplkit.load(path)
        ram_mb = rss_mb() - base - lazy_mb
        reps = max(5, args.reps // 3)
        through_hdf5 = pplkit.load(path, lazy=True)
        through_hdf5.sample(1, 0, fields="image")
        reader = through_hdf5._on_disk("frames/image")
        reader._raw = None  # the frames' chunks read by HDF5 instead of pread + zlib
        reader._cache.clear()
        f = h5py.File(path, "r")
        d_img = f["frames/image"]

        def h5py_per_segment() -> object:
            p = rng.integers(0, len(pair_a), size=B_IMAGES)
            starts = step_index[np.concatenate([pair_a[p], pair_b[p]])]  # frame row = step row here
            return [d_img[s:s + L] for s in starts.tolist()]

        readers = {
            "numpy fancy indexing of frames, in RAM (reference)": numpy_batch,
            "pplkit.load(path).sample, in RAM, image": lambda: ram.sample(B_IMAGES, rng, fields="image"),
            "pplkit.load(path).sample, in RAM, every key": lambda: ram.sample(B_IMAGES, rng),
            "pplkit lazy sample, image": lambda: lazy.sample(B_IMAGES, rng, fields="image"),
            "pplkit lazy sample, every key": lambda: lazy.sample(B_IMAGES, rng),
            "pplkit lazy sample, image, chunks read by HDF5": lambda: through_hdf5.sample(B_IMAGES, rng, fields="image"),
            "h5py, one slice of frames per segment": h5py_per_segment,
        }
        rows = interleaved(readers, reps)  # one batch of each reader per round: a shared machine's load hits all alike
        f.close()
        ref = rows["numpy fancy indexing of frames, in RAM (reference)"]
        payload = 2 * B_IMAGES * L * SIZE * SIZE * 3
        print(f"\nbatch of {B_IMAGES} pairs × {L} steps of {SIZE}×{SIZE} images ({payload / 2**20:.0f} MiB of image_a/image_b), "
              f"warm page cache (median of {reps} rounds, each reader once per round)")
        print(f"{'reader':<52} {'ms / batch':>11} {'× numpy':>9} {'frames/s':>11}")
        for name, seconds in rows.items():
            print(f"{name:<52} {seconds * 1e3:>11.2f} {seconds / ref:>9.2f} {2 * B_IMAGES * L / seconds:>11.0f}")
        print(f"resident memory added: lazy {lazy_mb:.0f} MiB, in RAM {ram_mb:.0f} MiB (frames decoded: "
              f"{in_ram.nbytes / 2**20:.0f} MiB; file {path.stat().st_size / 2**20:.0f} MiB)")
        lazy.close()
        ram.close()
        through_hdf5.close()
    return 0


def drop_page_cache(path: Path) -> None:
    """Ask the kernel to forget ``path``'s cached pages (they must not be mapped by this process)."""
    fd = os.open(path, os.O_RDONLY)
    try:
        os.posix_fadvise(fd, 0, 0, os.POSIX_FADV_DONTNEED)
    finally:
        os.close(fd)


def cold_cache(path: Path, reps: int) -> tuple[float, float]:
    """(median seconds of a lazy batch with the file's pages dropped first, cold sequential MiB/s of the file)."""
    import shutil

    import pplkit

    # A copy nobody has mapped: the kernel keeps mapped pages whatever it is advised.
    copy = path.with_name("dataset-cold.h5")
    shutil.copyfile(path, copy)
    with open(copy, "rb+") as f:
        os.fsync(f.fileno())  # dirty pages cannot be dropped
    path = copy
    times = []
    for i in range(reps):
        ds = pplkit.load(path, lazy=True)  # opening reads the small arrays; the batch's pages are dropped after
        drop_page_cache(path)
        t = time.perf_counter()
        ds.sample(B, i)
        times.append(time.perf_counter() - t)
        ds.close()
        del ds
        gc.collect()
    drop_page_cache(path)
    t = time.perf_counter()
    with open(path, "rb", buffering=0) as f:
        while f.read(4 << 20):
            pass
    seq = path.stat().st_size / 2**20 / (time.perf_counter() - t)
    return statistics.median(times), seq


def loader_rates(ds: object, batches: int, rounds: int) -> dict[int, float]:
    """Batches/s of ``ds.torch_loader(B, num_workers=n)`` for n = 0, 1, 2: median of alternating rounds."""
    iterators = {}
    for workers in (0, 1, 2):
        loader = ds.torch_loader(B, num_workers=workers, drop_last=True, persistent_workers=workers > 0)

        def forever(loader: object = loader) -> object:
            while True:  # passes over the pairs, one after another
                yield from loader

        iterators[workers] = forever()
        next(iterators[workers])  # workers started, first batch out
    rates: dict[int, list[float]] = {n: [] for n in iterators}
    for _ in range(rounds):
        for workers, it in iterators.items():
            t = time.perf_counter()
            for _ in range(batches):
                next(it)
            rates[workers].append(batches / (time.perf_counter() - t))
    for it in iterators.values():
        it.close()
    return {n: statistics.median(v) for n, v in rates.items()}


if __name__ == "__main__":
    sys.exit(main())
