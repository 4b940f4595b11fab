"""Training speed: a trainer step of each example against a bare forward + backward of the same networks.

For each method (SFT, P-IQL, CPL, PPL) two loops run on one torch thread, alternating, for
``--steps`` steps each:

- **trainer**: the example itself (``examples/train_*.py --eval-episodes 0 --heldout-pairs 0``),
  its own CPU-time rate of training steps (examples/common.py: ``Run.steps_per_cpu_second``,
  loading and evaluation left out) — a fresh batch from the loader every step, the numpy → torch
  conversions, the optimizer and scheduler steps, its logging;
- **bare**: in this process, the same networks (same widths, same ``common.Actor``, P-IQL's
  ``Ensemble``) and the same loss on one batch made once, as tensors: forward, backward and the
  optimizer step, nothing else — what the maths costs.

The ratio bare / trainer is the share of a trainer step spent on its maths (target ≥ 0.8). The
phase timed is the one that makes most of a run: SFT's cloning of the preferred segments, CPL's
and PPL's preference loss (``--bc-steps 0``), P-IQL after its reward model is fit (IQL's three
updates and the frozen reward model's forward; ``--reward-steps 0``). The dataset is synthetic
with Meta-World's sizes (button-press-v3: 39-dim observations, 4-dim actions) and 64-step
segments, unless ``--dataset`` names one.

    python -m benchmarks.bench_learning_speed                  # batch 64, width 256 (the cpu protocol)
    python -m benchmarks.bench_learning_speed --batch 96 --hidden 512 --steps 50   # the paper protocol
    python -m benchmarks.bench_learning_speed --quick
"""

from __future__ import annotations

import argparse
import importlib.util
import re
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
METHODS = {"sft": ("train_cpl.py", ["--sft", "--bc-steps", "0"]), "piql": ("train_piql.py", ["--reward-steps", "0"]),
           "cpl": ("train_cpl.py", ["--bc-steps", "0"]), "ppl": ("train_ppl.py", ["--bc-steps", "0"])}
LABELS = {"sft": "SFT", "piql": "P-IQL", "cpl": "CPL", "ppl": "PPL"}


def example(name: str) -> Any:
    """An example module (``common``, ``train_ppl`` …), imported from examples/."""
    if str(ROOT / "examples") not in sys.path:
        sys.path.insert(0, str(ROOT / "examples"))
    if name in sys.modules:
        return sys.modules[name]
    spec = importlib.util.spec_from_file_location(name, ROOT / "examples" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module
    spec.loader.exec_module(module)
    return module


def synthetic_dataset(folder: Path, segments: int) -> Path:
    """A dataset with button-press-v3's spaces, 64-step segments and SAC policy labels (no simulator needed)."""
    from pplkit.export import export_hdf5
    from pplkit.export.config import ExportConfig
    from pplkit.storage.labels import write_labels
    from pplkit.storage.rollouts import write_rollouts
    from tests.fixtures_dataset import synthetic_labels, synthetic_rollouts

    r = synthetic_rollouts("button-press-v3", lengths=(500,) * 20, seed=0)
    rsha = write_rollouts(folder / "rollouts.h5", r)
    provenance = {"rollouts": {"path": str(folder / "rollouts.h5"), "content_sha256": rsha}}
    write_labels(folder / "labels.h5", synthetic_labels(r, length=64, n_segments=segments, pairing="dense",
                                                        provenance=provenance))
    export_hdf5(ExportConfig(), folder / "labels.h5", folder / "dataset.h5")
    return folder / "dataset.h5"


def trainer_rate(method: str, dataset: Path, args: argparse.Namespace) -> float:
    """CPU seconds per training step of the example (its own rate: loading and evaluation left out)."""
    script, extra = METHODS[method]
    cmd = [sys.executable, str(ROOT / "examples" / script), "--dataset", str(dataset), "--steps", str(args.steps),
           "--batch-size", str(args.batch), "--hidden", str(args.hidden), "--eval-episodes", "0",
           "--heldout-pairs", "0", "--log-every", str(args.steps), "--threads", "1", *extra]
    proc = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, env={"OMP_NUM_THREADS": "1", **_env()})
    line = [ln for ln in proc.stdout.splitlines() if ln.startswith(f"step {args.steps}:")]
    if proc.returncode != 0 or not line:
        raise SystemExit(f"error: {' '.join(cmd)} failed: {(proc.stderr.strip().splitlines() or ['no output'])[-1]}")
    return 1.0 / float(re.search(r"\(([\d.]+) per CPU s\)", line[0]).group(1))


def _env() -> dict[str, str]:
    import os

    return {k: v for k, v in os.environ.items() if k != "OMP_NUM_THREADS"}


def bare_step(method: str, dataset: Path, args: argparse.Namespace) -> Callable[[], None]:
    """One step of the method's maths on a fixed batch: forward, backward, optimizer step (a closure)."""
    import torch
    import torch.nn.functional as F

    import pplkit

    common = example("common")
    ds = pplkit.load(dataset)
    b = ds.get_batch(np.random.default_rng(0).integers(0, len(ds), size=args.batch))
    low, high = ds.action_space.low.astype(np.float64), ds.action_space.high.astype(np.float64)
    obs = torch.as_tensor(np.concatenate([b["obs_a"], b["obs_b"]]))
    act = common.unit_actions(np.concatenate([b["act_a"], b["act_b"]]), low, high)
    p = torch.as_tensor(b["label"], dtype=torch.float32)
    obs_dim, act_dim, L = obs.shape[-1], act.shape[-1], obs.shape[1]
    actor = common.Actor(obs_dim, act_dim, args.hidden)
    optim = torch.optim.Adam(actor.parameters(), lr=1e-4)

    def update(loss: torch.Tensor, opt: torch.optim.Optimizer) -> None:
        opt.zero_grad()
        loss.backward()
        opt.step()

    if method == "sft":
        keep = torch.cat([p >= 0.5, p <= 0.5]).float()
        return lambda: update(-(keep[:, None] * actor.log_prob(obs, act)).sum() / (keep.sum() * L), optim)
    if method == "cpl":
        def cpl() -> None:
            score_a, score_b = (0.1 * actor.log_prob(obs, act).sum(-1)).chunk(2)
            update((p * F.softplus(-(score_a - 0.5 * score_b)) + (1 - p) * F.softplus(-(score_b - 0.5 * score_a))).mean(),
                   optim)
        return cpl
    if method == "ppl":
        ppl = example("train_ppl")
        beta_mean = torch.as_tensor(np.concatenate([b["dist_mean_a"], b["dist_mean_b"]]))
        beta_log_std = torch.as_tensor(np.concatenate([b["dist_log_std_a"], b["dist_log_std_b"]]))
        discount = torch.as_tensor(0.99 ** np.arange(L), dtype=torch.float32)
        weights = ppl.kl_weights(L, 0.99, False)

        def ppl_step() -> None:
            mean, log_std = actor(obs)
            log_prob = common.squashed_log_prob(mean, log_std, act)
            kl = ppl.gaussian_kl(beta_mean, beta_log_std, mean, log_std)
            score_a, score_b = (0.1 * (discount * (log_prob - kl @ weights)).sum(-1)).chunk(2)
            update((p * F.softplus(-(score_a - 0.5 * score_b)) + (1 - p) * F.softplus(-(score_b - 0.5 * score_a))).mean(),
                   optim)
        return ppl_step
    piql = example("train_piql")
    reward = piql.Ensemble(1, obs_dim + act_dim, args.hidden)
    critic = piql.Ensemble(2, obs_dim + act_dim, args.hidden)
    value = piql.Ensemble(1, obs_dim, args.hidden)
    target = piql.Ensemble(2, obs_dim + act_dim, args.hidden).requires_grad_(False)
    opts = [torch.optim.Adam(m.parameters(), lr=3e-4) for m in (critic, value)]
    sa = torch.cat([obs, act], -1)

    def piql_step() -> None:
        with torch.no_grad():
            r = reward(sa)[0][:, :-1]
            q_target = target(sa[:, :-1]).min(0).values
        v = value(obs[:, :-1])[0]
        update(piql.expectile_loss(q_target - v, 0.7).mean(), opts[1])
        with torch.no_grad():
            weight = torch.exp((q_target - v) * 3).clamp(max=100)
        update(-(weight * actor.log_prob(obs[:, :-1], act[:, :-1])).mean(), optim)
        with torch.no_grad():
            backup = r + 0.99 * value(obs[:, 1:])[0]
        update((critic(sa[:, :-1]) - backup).pow(2).mean(), opts[0])
        with torch.no_grad():
            for w_t, w in zip(target.parameters(), critic.parameters()):
                w_t.lerp_(w, 0.005)
    return piql_step


def bare_rate(method: str, dataset: Path, args: argparse.Namespace) -> float:
    """CPU seconds per bare step (``--steps`` of them, the first one included as in the trainer's rate)."""
    step = bare_step(method, dataset, args)
    start = time.process_time()
    for _ in range(args.steps):
        step()
    return (time.process_time() - start) / args.steps


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--dataset", type=Path, help="a dataset to time on (default: a synthetic one, Meta-World sizes)")
    parser.add_argument("--methods", default=",".join(METHODS), help="comma-separated: sft, piql, cpl, ppl")
    parser.add_argument("--steps", type=int, default=200)
    parser.add_argument("--rounds", type=int, default=3, help="alternating rounds; the median is reported")
    parser.add_argument("--batch", type=int, default=64)
    parser.add_argument("--hidden", type=int, default=256)
    parser.add_argument("--quick", action="store_true", help="30 steps, 1 round, batch 16, width 64")
    args = parser.parse_args(argv)
    if args.quick:
        args.steps, args.rounds, args.batch, args.hidden = 30, 1, 16, 64
    methods = [m.strip() for m in args.methods.split(",") if m.strip()]
    for m in methods:
        if m not in METHODS:
            print(f"error: unknown method {m!r} — choose from {', '.join(METHODS)}", file=sys.stderr)
            return 2
    if min(args.steps, args.rounds, args.batch, args.hidden) < 1:
        print("error: --steps, --rounds, --batch and --hidden must be at least 1", file=sys.stderr)
        return 2
    import torch

    example("common").prepare_torch(0, 1)
    torch.set_num_threads(1)
    with tempfile.TemporaryDirectory(prefix="bench_learning_speed_") as tmp:
        dataset = args.dataset or synthetic_dataset(Path(tmp), segments=400)
        times: dict[str, dict[str, list[float]]] = {m: {"trainer": [], "bare": []} for m in methods}
        for _ in range(args.rounds):
            for m in methods:
                times[m]["trainer"].append(trainer_rate(m, dataset, args))
                times[m]["bare"].append(bare_rate(m, dataset, args))
    print(f"training step vs bare forward + backward + optimizer step, batch {args.batch} pairs, width {args.hidden}, "
          f"{args.steps} steps, {args.rounds} alternating round(s), one thread (CPU ms per step, medians; the ratio is "
          f"the median of each round's bare / trainer, so load that drifts between rounds cancels)")
    print("| method | trainer ms/step | bare ms/step | bare / trainer | range over rounds |\n|---|---|---|---|---|")
    worst = float("inf")
    for m in methods:
        ratios = [b / t for b, t in zip(times[m]["bare"], times[m]["trainer"])]
        ratio = statistics.median(ratios)
        worst = min(worst, ratio)
        print(f"| {LABELS[m]} | {1000 * statistics.median(times[m]['trainer']):.1f} | "
              f"{1000 * statistics.median(times[m]['bare']):.1f} | {ratio:.2f} | {min(ratios):.2f}–{max(ratios):.2f} |")
    print(f"lowest ratio {worst:.2f} (target ≥ 0.8)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
