"""pplkit.load: batches equal the source arrays, in RAM and lazily; torch, D4RL and episode views."""

from __future__ import annotations

import shutil

import h5py
import numpy as np
import pytest

import pplkit
import pplkit.loader
from pplkit.errors import DatasetFileError, PplkitError
from pplkit.export import export_hdf5
from pplkit.export.config import ExportConfig
from pplkit.loader import BATCH_KEYS, FIELDS, PreferenceDataset
from pplkit.storage.lazy_arrays import WindowReader
from tests.fixtures_dataset import write_dataset_files

# Episodes longer than the 256-row HDF5 chunks, so lazy reads span chunks and runs.
LONG = (300, 280, 520, 90, 260, 400)


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    folder = tmp_path_factory.mktemp("load")
    from stable_baselines3 import SAC

    files = write_dataset_files(folder, lengths=LONG, length=64, n_segments=40)
    out = folder / "dataset.h5"
    # the rollouts' oracle episodes are stochastic (kind sac): its reference is recorded in the env
    ckpt = folder / "oracle.zip"
    SAC("MlpPolicy", "Pendulum-v1", policy_kwargs={"net_arch": [8, 8]}, seed=0, device="cpu").save(ckpt)
    export_hdf5(ExportConfig(), files.labels_path, out, oracle=ckpt)
    return files, out


def expected_batch(files, pairs):
    """The batch of ``pairs`` gathered by hand from the source arrays."""
    lb, r = files.labels, files.rollouts
    a, b = lb.pair_a[pairs], lb.pair_b[pairs]
    rows = lambda s: lb.segment_step_index[s][:, None] + np.arange(lb.length)  # noqa: E731
    out = {}
    for side, seg in (("a", a), ("b", b)):
        out[f"obs_{side}"] = r.observations[rows(seg)]
        out[f"act_{side}"] = r.actions[rows(seg)]
        out[f"rew_{side}"] = r.rewards[rows(seg)]
        out[f"success_{side}"] = r.success[rows(seg)]
        out[f"timestep_{side}"] = r.timestep[rows(seg)]
        out[f"log_prob_{side}"] = lb.policy_labels.log_prob[seg]
        out[f"dist_mean_{side}"] = lb.policy_labels.dist_mean[seg]
        out[f"dist_log_std_{side}"] = lb.policy_labels.dist_log_std[seg]
        out[f"segment_{side}"] = seg
        out[f"policy_{side}"] = lb.segment_policy[seg]
    out.update(score_a=lb.score_a[pairs], score_b=lb.score_b[pairs], pair=np.asarray(pairs), label=lb.label[pairs],
               probability=lb.probability[pairs], flip_probability=lb.flip_probability[pairs])
    return out


def assert_batch_equal(got, want):
    assert set(got) == set(want)
    for key in want:
        assert got[key].dtype == want[key].dtype, key
        np.testing.assert_array_equal(got[key], want[key], err_msg=key)


@pytest.mark.parametrize("lazy", [False, True])
def test_round_trip_equals_the_source_arrays(exported, lazy):
    files, path = exported
    ds = pplkit.load(path, lazy=lazy)
    M = files.labels.n_pairs
    assert len(ds) == M and ds.n_segments == 40 and ds.segment_length == 64 and ds.lazy == lazy
    assert_batch_equal(ds.get_batch(np.arange(M)), expected_batch(files, np.arange(M)))
    pairs = np.array([3, 0, 3, M - 1])  # repeats and arbitrary order
    assert_batch_equal(ds.get_batch(pairs), expected_batch(files, pairs))
    one = ds[2]
    want = {k: v[0] for k, v in expected_batch(files, np.array([2])).items()}
    assert one["obs_a"].shape == (64, 3)
    for key in want:
        np.testing.assert_array_equal(one[key], want[key])
    np.testing.assert_array_equal(ds[-1]["label"], files.labels.label[-1])
    with pytest.raises(IndexError):
        ds.get_batch(np.array([M]))
    # every key but the images (this file has no frames: tests/test_images_load.py)
    keys = {k for k in BATCH_KEYS if not k.startswith("image_")}
    assert keys | {k[:-1] + "b" for k in keys if k.endswith("_a")} == set(one)
    ds.close()


def _write_layouts(path, data):
    """``data`` stored four ways: contiguous, chunks in order, gzip chunks, chunks written last-first."""
    with h5py.File(path, "w") as f:
        f.create_dataset("contiguous", data=data)
        f.create_dataset("in_order", data=data, chunks=(16, 3))
        f.create_dataset("gzip", data=data, chunks=(16, 3), compression="gzip", shuffle=True)
        ds = f.create_dataset("out_of_order", shape=data.shape, dtype=data.dtype, chunks=(16, 3))
        for lo in range(992, -1, -16):  # the file then holds the last chunk first
            ds[lo:lo + 16] = data[lo:lo + 16]
        f.create_dataset("big_endian", data=data.astype(">f4"))  # contiguous, but not in this machine's byte order


def test_lazy_window_reads_match_numpy_for_every_layout(tmp_path):
    rng = np.random.default_rng(0)
    data = rng.normal(size=(1000, 3)).astype(np.float32)
    _write_layouts(tmp_path / "x.h5", data)
    mapped = {}
    with h5py.File(tmp_path / "x.h5", "r") as f:
        for name in ("contiguous", "in_order", "gzip", "out_of_order", "big_endian"):
            # A cache of 4 chunks (the least it keeps): later windows need chunks it has dropped.
            array = WindowReader(f[name], tmp_path / "x.h5", cache_bytes=4 * 16 * 3 * 4)
            mapped[name] = array.mapped
            for width in (1, 5, 16, 40, 5, 1):
                starts = np.concatenate([[0, 1000 - width, 500, 500], rng.integers(0, 1000 - width, size=30)])
                got = array.windows(starts, width)
                want = data[starts[:, None] + np.arange(width)] if width > 1 else data[starts]
                assert type(got) is np.ndarray and got.dtype == f[name].dtype
                np.testing.assert_array_equal(got, want, err_msg=f"{name} width {width}")
                assert len(array._cache) <= 4
            np.testing.assert_array_equal(array.rows(slice(990, 1000)), data[990:])
            array.close()
    # Only bytes that form one in-order run in the file, in native byte order, are memory-mapped.
    assert mapped == {"contiguous": True, "in_order": True, "gzip": False, "out_of_order": False, "big_endian": False}


def test_uncompressed_exports_are_mapped_and_compressed_ones_are_not(exported, tmp_path):
    files, path = exported
    lazy = pplkit.load(path, lazy=True)
    assert set(lazy.mapped_arrays) >= {"steps/observations", "steps/actions", "steps/rewards", "policy_labels/log_prob"}
    assert pplkit.load(path).mapped_arrays == []
    export_hdf5(ExportConfig(compression="gzip"), files.labels_path, tmp_path / "gz.h5")
    assert pplkit.load(tmp_path / "gz.h5", lazy=True).mapped_arrays == []


def test_fields_limit_a_batch_to_the_arrays_asked_for(exported):
    files, path = exported
    pairs = np.array([3, 0, 7])
    for lazy in (False, True):
        ds = pplkit.load(path, lazy=lazy)
        got = ds.get_batch(pairs, fields=("obs", "log_prob"))
        want = expected_batch(files, pairs)
        per_pair = {k for k in want if not k.startswith(tuple(f"{f}_" for f in FIELDS))}
        assert set(got) == {"obs_a", "obs_b", "log_prob_a", "log_prob_b"} | per_pair
        for key in got:
            np.testing.assert_array_equal(got[key], want[key], err_msg=key)
        assert set(ds.sample(4, 0, fields="act")) == {"act_a", "act_b"} | per_pair
        with pytest.raises(PplkitError, match="unknown batch field 'observations'"):
            ds.sample(4, 0, fields=["observations"])


def test_sample_is_deterministic_for_a_seeded_rng(exported):
    _, path = exported
    ds = pplkit.load(path)
    lazy = pplkit.load(path, lazy=True)
    a = ds.sample(32, np.random.default_rng(5))
    b = ds.sample(32, np.random.default_rng(5))
    c = lazy.sample(32, 5)  # an int seed is default_rng(seed)
    assert_batch_equal(a, b)
    assert_batch_equal(a, c)
    assert not np.array_equal(a["pair"], ds.sample(32, np.random.default_rng(6))["pair"])
    assert a["obs_a"].shape == (32, 64, 3) and a["label"].shape == (32,)


def test_iterate_visits_every_pair_once(exported):
    files, path = exported
    ds = pplkit.load(path)
    M = files.labels.n_pairs
    seen = np.concatenate([b["pair"] for b in ds.iterate(7, shuffle=True, seed=1)])
    assert sorted(seen) == list(range(M))
    again = np.concatenate([b["pair"] for b in ds.iterate(7, shuffle=True, seed=1)])
    np.testing.assert_array_equal(seen, again)
    np.testing.assert_array_equal(np.concatenate([b["pair"] for b in ds.iterate(7, shuffle=False)]), np.arange(M))
    assert all(len(b["pair"]) == 7 for b in ds.iterate(7, drop_last=True))


@pytest.mark.parametrize("lazy", [False, True])
def test_torch_dataloader_with_two_workers(exported, lazy):
    import torch
    from torch.utils.data import DataLoader

    files, path = exported
    ds = pplkit.load(path, lazy=lazy)
    if lazy:
        ds.sample(2, 0)  # open the file in the parent first: workers must not reuse that handle
    tds = ds.torch()
    assert isinstance(tds, torch.utils.data.Dataset) and len(tds) == len(ds)
    loader = DataLoader(tds, batch_size=4, shuffle=False, num_workers=2)
    batches = list(loader)
    obs = torch.cat([b["obs_a"] for b in batches]).numpy()
    np.testing.assert_array_equal(obs, expected_batch(files, np.arange(len(ds)))["obs_a"])
    label = torch.cat([b["label"] for b in batches]).numpy()
    np.testing.assert_array_equal(label, files.labels.label)
    assert batches[0]["log_prob_b"].shape == (4, 64)


@pytest.mark.parametrize("workers", [0, 2])
def test_torch_loader_gives_whole_batches_of_tensors(exported, workers):
    import torch

    files, path = exported
    ds = pplkit.load(path, lazy=True)
    loader = ds.torch_loader(4, shuffle=False, num_workers=workers)
    batches = list(loader)
    assert all(isinstance(v, torch.Tensor) for b in batches for v in b.values())
    assert batches[0]["obs_a"].shape == (4, 64, 3) and batches[0]["label"].shape == (4,)
    pairs = torch.cat([b["pair"] for b in batches]).numpy()
    np.testing.assert_array_equal(pairs, np.arange(len(ds)))
    want = expected_batch(files, pairs)
    for key in ("obs_b", "act_a", "log_prob_b", "dist_mean_a", "label", "probability"):
        np.testing.assert_array_equal(torch.cat([b[key] for b in batches]).numpy(), want[key], err_msg=key)
    # Shuffled: a permutation of all pairs, the same for the same seed, a new one each pass.
    loader = ds.torch_loader(5, seed=3, fields=("obs",))
    first = torch.cat([b["pair"] for b in loader]).numpy()
    second = torch.cat([b["pair"] for b in loader]).numpy()
    again = torch.cat([b["pair"] for b in ds.torch_loader(5, seed=3)]).numpy()
    assert sorted(first) == list(range(len(ds))) and np.array_equal(first, again) and not np.array_equal(first, second)
    assert "act_a" not in next(iter(loader))


@pytest.mark.parametrize("context", ["fork", "spawn"])
def test_worker_batches_stay_intact_when_the_loader_reuses_its_buffers(exported, context):
    import torch

    files, path = exported
    ds = pplkit.load(path, lazy=True)
    # Batches of one pair: each worker writes many more batches than it has ring slots, and
    # every batch is kept, so a slot rewritten too early or a shared view would show here.
    loader = ds.torch_loader(1, shuffle=False, num_workers=2, multiprocessing_context=context)
    assert type(loader._packer).__name__ == ("_RingPacker" if context == "fork" else "_PipePacker")
    kept = list(loader)
    assert len(kept) == len(ds) > 4 * 2 * 2
    want = expected_batch(files, np.arange(len(ds)))
    for key in ("obs_a", "act_b", "success_a", "timestep_b", "dist_log_std_b", "segment_a", "pair"):
        got = torch.cat([b[key] for b in kept]).numpy()
        assert got.dtype == want[key].dtype, key
        np.testing.assert_array_equal(got, want[key], err_msg=key)


def _distributed_rank(rank, world, init_file, path, out):
    import torch.distributed as dist
    from torch.utils.data import DistributedSampler

    dist.init_process_group("gloo", init_method=f"file://{init_file}", rank=rank, world_size=world)
    try:
        ds = pplkit.load(path, lazy=True)
        sampler = DistributedSampler(ds.torch(), num_replicas=world, rank=rank, shuffle=True, seed=0, drop_last=True)
        seen = []
        for epoch in (0, 1):
            sampler.set_epoch(epoch)
            seen.append(np.concatenate([b["pair"].numpy() for b in ds.torch_loader(3, sampler=sampler, num_workers=1)]))
            first = next(iter(ds.torch_loader(3, sampler=sampler)))
            np.testing.assert_array_equal(first["obs_a"].numpy(), ds.get_batch(first["pair"].numpy())["obs_a"])
        everyone = [None] * world
        dist.all_gather_object(everyone, [s.tolist() for s in seen])
        if rank == 0:
            np.save(out, np.array(everyone, dtype=np.int64))
    finally:
        dist.destroy_process_group()


@pytest.mark.slow  # child processes
def test_distributed_sampler_gives_each_rank_disjoint_pairs(exported, tmp_path):
    import torch.multiprocessing as mp

    _, path = exported
    out = tmp_path / "seen.npy"
    mp.spawn(_distributed_rank, args=(2, tmp_path / "init", path, out), nprocs=2, join=True)
    seen = np.load(out)  # (rank, epoch, pairs)
    M = len(pplkit.load(path))
    assert seen.shape == (2, 2, M // 2)
    for epoch in (0, 1):
        a, b = seen[0, epoch], seen[1, epoch]
        assert not set(a) & set(b)  # disjoint
        assert len(set(a) | set(b)) == 2 * (M // 2)  # and together all pairs (drop_last: up to one left out)
    assert not np.array_equal(seen[0, 0], seen[0, 1])  # set_epoch reshuffles


@pytest.mark.parametrize("lazy", [False, True])
def test_transitions_are_d4rl_style(exported, lazy):
    files, path = exported
    r = files.rollouts
    t = pplkit.load(path, lazy=lazy).transitions()
    np.testing.assert_array_equal(t["observations"], r.observations)
    np.testing.assert_array_equal(t["actions"], r.actions)
    np.testing.assert_array_equal(t["rewards"], r.rewards)
    np.testing.assert_array_equal(t["timeouts"], r.truncations)
    np.testing.assert_array_equal(t["terminals"], r.terminations)
    np.testing.assert_array_equal(t["infos/action_log_probs"], r.log_prob)
    last = r.episode_offset + r.episode_length - 1
    np.testing.assert_array_equal(t["next_observations"][last], r.final_observation)
    inner = np.setdiff1d(np.arange(r.n_steps), last)
    np.testing.assert_array_equal(t["next_observations"][inner], r.observations[inner + 1])


def test_episodes_policies_spaces_env_and_provenance(exported):
    files, path = exported
    r = files.rollouts
    ds = pplkit.load(path, lazy=True)
    episodes = list(ds.episodes())
    assert len(episodes) == r.n_episodes
    for ep in episodes:
        sl = r.episode_slice(ep["id"])
        np.testing.assert_array_equal(ep["observations"][:-1], r.observations[sl])
        np.testing.assert_array_equal(ep["observations"][-1], r.final_observation[ep["id"]])
        np.testing.assert_array_equal(ep["log_prob"], r.log_prob[sl])
        assert ep["policy_id"] == r.policies[r.episode_policy[ep["id"]]].id
        assert ep["return"] == pytest.approx(r.episode_return[ep["id"]])
    assert list(ds.policies["id"]) == r.policy_ids() and list(ds.policies["kind"]) == ["random", "sac", "sac"]
    assert ds.observation_space == r.observation_space and ds.action_space == r.action_space
    env = ds.make_env()
    obs, _ = env.reset(seed=0)
    assert env.spec.id == "Pendulum-v1" and obs.shape == (3,)
    env.close()
    assert ds.provenance["rollouts"]["content_sha256"] == files.rollouts_sha256
    ref = ds.reference_scores
    assert ref["ref_min_score"] == pytest.approx(r.episode_return[r.episode_policy == 0].mean())
    assert ref["oracle"]["source"] == "env" and ref["oracle"]["episodes"] == ref["num_episodes"] == int((r.episode_policy == 0).sum())
    assert ds.label_definitions == 3
    lo, hi = ref["ref_min_score"], ref["ref_max_score"]
    assert ds.normalized_score(hi) == pytest.approx(1.0) and ds.normalized_score(lo) == pytest.approx(0.0)
    assert ds.has_policy_labels and ds.policy_label_mode == "true" and ds.label_score == "advantage"
    assert "40 segments of 64 steps" in repr(ds)


def test_dataset_without_policy_labels_has_no_policy_label_keys(tmp_path):
    files = write_dataset_files(tmp_path / "d", policy_labels=False)
    export_hdf5(ExportConfig(), files.labels_path, tmp_path / "ds.h5")
    ds = pplkit.load(tmp_path / "ds.h5", lazy=True)
    batch = ds.sample(3, 0)
    assert not ds.has_policy_labels and ds.policy_label_mode is None and "log_prob_a" not in batch


def test_load_refuses_files_that_are_not_datasets(exported, tmp_path):
    files, path = exported
    with pytest.raises(DatasetFileError, match=r"rollouts file .*pplkit export hdf5"):
        pplkit.load(files.rollouts_path)
    with pytest.raises(DatasetFileError, match="labels file"):
        pplkit.load(files.labels_path)
    with pytest.raises(DatasetFileError, match="does not exist"):
        pplkit.load(tmp_path / "nope.h5")
    newer = tmp_path / "newer.h5"
    shutil.copy(path, newer)
    with h5py.File(newer, "r+") as f:
        f.attrs["schema_version"] = 2
    with pytest.raises(DatasetFileError, match="schema version 2"):
        pplkit.load(newer)
    truncated = tmp_path / "truncated.h5"
    truncated.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    for lazy in (False, True):
        with pytest.raises(DatasetFileError):
            pplkit.load(truncated, lazy=lazy)


@pytest.mark.parametrize("array, value, message", [
    ("segments/step_index", 10**6, "outside its episode"),
    ("pairs/b", 999, "pairs/b refers to segments"),
    ("episodes/offset", 5, "do not tile"),
])
def test_load_refuses_bad_references(exported, tmp_path, array, value, message):
    _, path = exported
    bad = tmp_path / "bad.h5"
    shutil.copy(path, bad)
    with h5py.File(bad, "r+") as f:
        f[array][0] = value
    for lazy in (False, True):
        with pytest.raises(DatasetFileError, match=message):
            pplkit.load(bad, lazy=lazy)


def test_load_is_the_package_function_and_errors_are_pplkit_errors(exported):
    _, path = exported
    assert callable(pplkit.load) and isinstance(pplkit.load(path), PreferenceDataset)
    assert issubclass(DatasetFileError, PplkitError)
    # the loader module has its own name, so neither hides the other
    assert pplkit.loader.PreferenceDataset is pplkit.PreferenceDataset is PreferenceDataset
    assert pplkit.loader.load is pplkit.load


def test_lazy_reads_of_a_compressed_export_equal_in_ram(exported, tmp_path):
    files, _ = exported
    path = tmp_path / "gzip.h5"
    export_hdf5(ExportConfig(compression="lzf"), files.labels_path, path)
    with h5py.File(path, "r") as f:
        assert f["steps/observations"].compression == "lzf"
    pairs = np.arange(len(files.labels.pair_a))[::-1]
    assert_batch_equal(pplkit.load(path, lazy=True).get_batch(pairs), expected_batch(files, pairs))


@pytest.mark.slow
def test_fuzzed_files_raise_only_dataset_file_errors(tmp_path_factory):
    from hypothesis import HealthCheck, given, settings
    from hypothesis import strategies as st

    folder = tmp_path_factory.mktemp("fuzz")
    files = write_dataset_files(folder, lengths=(40, 30, 50), length=8, n_segments=10)
    export_hdf5(ExportConfig(), files.labels_path, folder / "dataset.h5")
    original = (folder / "dataset.h5").read_bytes()

    @settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
    @given(st.lists(st.tuples(st.integers(0, len(original) - 1), st.integers(0, 255)), min_size=1, max_size=8),
           st.booleans())
    def check(flips, lazy):
        data = bytearray(original)
        for pos, value in flips:
            data[pos] = value
        path = folder / "fuzzed.h5"
        path.write_bytes(bytes(data))
        try:
            ds = pplkit.load(path, lazy=lazy)
            ds.get_batch(np.arange(len(ds)))
            ds.transitions()
            ds.close()
        except DatasetFileError:
            pass

    check()
