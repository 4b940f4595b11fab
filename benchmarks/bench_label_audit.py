"""How right are the labels? The label audit of raw, no-floor and refit labels on the heterogeneous-dense datasets.

For each task this builds (``pplkit build``, cached under ``--work/datasets``, the layout
bench_learning uses, so both benchmarks share the datasets):

* ``TASK-heterogeneous-dense`` — the shipped recipe: labels of the shipped oracle's critic, with
  policy-regret's KL log-std floor at its default (−5);
* the same rollouts labelled with ``--kl-log-std-min none`` (no floor; label definitions 2);
* ``TASK-heterogeneous-dense-refit`` — the same rollouts, segments and pairs, labelled by the
  oracle whose critics were refit on them first (CPL's procedure, the recipe's ``[refit]``).

Then it audits all three against one ground truth (``pplkit audit``: the first audit rolls the
oracle out from the restored states, the other two ``--reuse`` its values), and prints per task
and labels the agreement of each score model's labels with the Monte-Carlo truth on the
resolved pairs, the agreement with the model's own ideal, Spearman ρ, and the refit's TD
errors (from the refit zoo's zoo.json). Sizes: ``--pairs`` 120, ``--rollouts`` 8, ``--horizon``
400 by default, about 1.5 M env steps per task (25–60 minutes on one core).

Run: ``python -m benchmarks.bench_label_audit [--tasks plate-slide,drawer-open] [--work DIR] [--results FILE]``.
Finished builds and audits are reused: an interrupted run resumes.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
MODELS = ("advantage", "advantage-td", "policy-regret", "reward")


def pplkit(*args: str) -> None:
    exe = Path(sys.executable).with_name("pplkit")
    cmd = [str(exe) if exe.exists() else "pplkit", *args]
    proc = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, env={**os.environ, "OMP_NUM_THREADS": "1"})
    if proc.returncode != 0:
        raise SystemExit(f"error: {' '.join(cmd)} failed:\n{proc.stdout[-2000:]}{proc.stderr[-2000:]}")


def label_options(labels: Path) -> list[str]:
    """The label options a labels file was made with, as flags (to relabel its rollouts with one change)."""
    import h5py

    with h5py.File(labels, "r") as f:
        config = json.loads(f.attrs["provenance"])["config"]
        order = [p.decode() if isinstance(p, bytes) else str(p) for p in f["policies/id"][:]]
    # in the policy table's order: the segments are drawn policy by policy in the order the shares are given
    shares = ",".join(f"{k}={config['policies'][k]}" for k in sorted(config["policies"], key=order.index))
    return ["--score", ",".join(config["scores"]), "--label-score", config["label_score"], "--segments",
            str(config["segments"]), "--segment-length", str(config["segment_length"]), "--pairing", config["pairing"],
            "--policy-shares", shares, "--policy-labels", config["policy_labels"], "--gamma", str(config["gamma"]),
            "--value-samples", str(config["value_samples"]), "--seed", str(config["seed"])]


def cell(entry: dict | None) -> str:
    if not entry or not entry.get("n"):
        return "—"
    lo, hi = entry["ci95"]
    return f"{entry['rate']:.2f} [{lo:.2f}, {hi:.2f}]"


def before_after(td: dict, where: str) -> str:
    """``before → after`` of a refit record's mean TD error on ``where``."""
    part = td.get(where, {})
    return f"{part.get('before', float('nan')):.3g} → {part.get('after', float('nan')):.3g}"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--tasks", default="plate-slide,drawer-open")
    parser.add_argument("--pairs", type=int, default=120)
    parser.add_argument("--rollouts", type=int, default=8)
    parser.add_argument("--horizon", type=int, default=400)
    parser.add_argument("--processes", type=int, default=1)
    parser.add_argument("--work", type=Path, default=Path(os.environ.get("TMPDIR", "/tmp")) / "pplkit-bench-learning")
    parser.add_argument("--results", type=Path, default=None, help="also write the table (markdown) here")
    parser.add_argument("--reuse", default=None,
                        help="an earlier audit folder of the same rollouts and oracle whose state values the first "
                             "audit takes ({task} is replaced by the task), e.g. runs/audit-{task}")
    args = parser.parse_args(argv)
    sizes = ["--pairs", str(args.pairs), "--rollouts", str(args.rollouts), "--horizon", str(args.horizon),
             "--processes", str(args.processes)]
    lines = [f"sizes: {args.pairs} pairs, K = {args.rollouts} rollouts × H = {args.horizon} steps per state; "
             "agreement with the truth on resolved pairs (|ΔG| > 2 s.e.), Wilson 95% interval", "",
             "| task | labels | score model | agrees with G | agrees with own ideal | Spearman ρ |", "|---|---|---|---|---|---|"]
    td_lines = ["", "| task | TD error (rollouts) before → after | TD error (held-out oracle episodes) before → after |",
                "|---|---|---|"]
    for task in args.tasks.split(","):
        data = args.work / "datasets"
        raw, refit = data / f"{task}-heterogeneous-dense", data / f"{task}-heterogeneous-dense-refit"
        for recipe, out in ((raw.name, raw), (refit.name, refit)):
            if not (out / "labels.h5").exists():
                pplkit("build", recipe, "--out", str(out))
        zoo = ROOT / "datasets" / "oracles" / f"{task}-v3"
        nofloor = raw / "labels-no-kl-floor.h5"
        if not nofloor.exists():
            pplkit("label", str(raw / "rollouts.h5"), "--oracle", str(zoo), *label_options(raw / "labels.h5"),
                   "--kl-log-std-min", "none", "--out", str(nofloor))
        audits = args.work / "audit" / task
        audits.mkdir(parents=True, exist_ok=True)
        variants = [("no KL floor", nofloor, audits / "no-kl-floor"),
                    ("shipped (floor −5)", raw / "labels.h5", audits / "raw"),
                    ("critic refit", refit / "labels.h5", audits / "refit")]
        for i, (_name, labels, out) in enumerate(variants):
            if not (out / "audit.json").exists():
                first = args.reuse.replace("{task}", task) if args.reuse else None
                reuse = ["--reuse", str(variants[0][2])] if i else (["--reuse", first] if first else [])
                resume = ["--resume"] if (out / ".audit.json.parts").exists() else []
                pplkit("audit", str(labels), "--oracle", str(zoo), *sizes, *reuse, *resume, "--out", str(out))
        for name, _labels, out in variants:
            report = json.loads((out / "audit.json").read_text())
            for model in MODELS:
                entry = report["models"].get(model)
                if entry is None:
                    continue
                own = entry.get("own_truth", {}).get("agreement_resolved")
                rho = entry["spearman"]["all"]
                lines.append(f"| {task} | {name} | {model} | {cell(entry['agreement']['resolved'])} | {cell(own)} | "
                             f"{rho:.2f} |")
        truth = json.loads((variants[0][2] / "audit.json").read_text())
        lines.append(f"| {task} | (truth) | {truth['pairs']['resolved']} of {truth['pairs']['audited']} pairs resolved; "
                     f"median s.e. of G {truth['truth']['mc_se']['median']:.3g}, median |ΔG| "
                     f"{truth['truth']['abs_delta']['median']:.3g} | | | |")
        record = json.loads((refit / "refit-zoo" / "zoo.json").read_text()).get("refit", {})
        td = record.get("td_error", {})
        td_lines.append(f"| {task} | {before_after(td, 'rollouts')} | {before_after(td, 'heldout_oracle')} |")
    text = "\n".join(lines + td_lines) + "\n"
    print(text)
    if args.results is not None:
        args.results.write_text(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
