"""What the log-std floor in policy-regret's KL does to the demo's labels (docs/LABELS.md, "Bounding the log-std in the KL").

Usage::

    OMP_NUM_THREADS=1 pplkit build datasets/recipes/demo.toml --out /tmp/kl-demo
    OMP_NUM_THREADS=1 python -m benchmarks.bench_kl_bound /tmp/kl-demo/rollouts.h5 [--bounds none,-20,-5,-3]

It labels the rollouts as the recipe's ``[label]`` section does (``--recipe``, default the demo's)
once per floor, and prints per behaviour policy: the oracle's lowest log-std on its states,
the mean and largest per-step KL(β ‖ π*), the largest truncation-tail constant C, the mean
policy-regret (± std) and its KL share (mean |KL part| / (|advantage| + |entropy| + |KL part|),
KL part = recorded future + tail); and per floor, the labels that differ from the labels
without a floor (counted from the two labellings, and as the label stage reports it).
"""

from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path

import numpy as np
import tomllib

REPO = Path(__file__).resolve().parents[1]
DEMO = REPO / "datasets" / "recipes" / "demo.toml"


def _bound(text: str) -> float | None:
    return None if text.strip().lower() == "none" else float(text)


def main(argv: list[str] | None = None) -> dict:
    from pplkit.label import LabelConfig, build_labels
    from pplkit.label.analysis import kl_share
    from pplkit.label.critic import evaluate_kl_pair
    from pplkit.label.oracle_input import load_label_oracle
    from pplkit.label.truncation import tail_values, window_of
    from pplkit.options import options_from_mapping
    from pplkit.storage.rollouts import read_rollouts

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("rollouts", type=Path)
    ap.add_argument("--recipe", type=Path, default=DEMO)
    ap.add_argument("--bounds", default="none,-20,-5,-3")
    args = ap.parse_args(argv)
    recipe = tomllib.loads(args.recipe.read_text())
    section = dict(recipe["label"])
    oracle_policy = section.pop("oracle", "oracle")
    base = LabelConfig(**options_from_mapping(LabelConfig, section, f"[label] of {args.recipe}"))
    zoo = (args.recipe.parent / recipe["oracle"]["zoo"]).resolve()
    oracle = load_label_oracle(base, zoo, oracle_policy)
    r = read_rollouts(args.rollouts)
    bounds = [_bound(b) for b in args.bounds.split(",")]
    ids = [p.id for p in r.policies]

    import torch

    with torch.inference_mode():
        _, log_std, _ = oracle.model.actor.get_action_dist_params(torch.from_numpy(np.asarray(r.observations, np.float32)))
    min_ls = log_std.numpy().min(axis=1)
    step_policy = np.asarray(r.policy)
    ep_policy = np.asarray(r.episode_policy)
    open_end = ~np.asarray(r.episode_terminated, bool)
    for row, pid in enumerate(ids):
        ls = log_std.numpy()[step_policy == row]
        print(f"{pid}: oracle log-std on its states: min {ls.min():.2f}; share of (step, dim) below -5 "
              f"{np.mean(ls < -5):.4f}, below -3 {np.mean(ls < -3):.4f}")
    runs = {}
    for bound in bounds:
        config = dataclasses.replace(base, kl_log_std_min=bound)
        critic = config.critic_config()
        kl = evaluate_kl_pair(oracle.model, r, np.arange(r.n_steps), critic)[0]
        C = tail_values(kl, r.episode_offset, r.episode_length, open_end, critic.gamma, critic.truncation_tail,
                        window_of(critic.truncation_tail, critic.tail_window, critic.gamma))
        labels = build_labels(config, r, oracle, rollouts_path=str(args.rollouts))
        runs[bound] = {"kl": kl, "C": C, "labels": labels}
    ref = runs.get(None)
    print(f"oracle {oracle.id}, alpha {oracle.alpha:.4g}; {base.segments} segments of {base.segment_length}, "
          f"label score {base.chosen_label_score}")
    rows = []
    for bound, run in runs.items():
        lb = run["labels"]
        share = kl_share(lb) or {}
        pr = lb.scores["policy-regret"]
        report = lb.provenance["scores"]["kl_log_std_min"]
        by_hand = None if ref is None else int(np.count_nonzero(lb.label != ref["labels"].label))
        for row, pid in enumerate(ids):
            steps = step_policy == row
            v = pr[lb.segment_policy == row]
            rows.append({
                "bound": bound, "policy": pid, "min_log_std": float(min_ls[steps].min()),
                "mean_kl": float(run["kl"][steps].mean()), "max_kl": float(run["kl"][steps].max()),
                "max_C": float(run["C"][ep_policy == row].max()), "mean_pr": float(v.mean()), "std_pr": float(v.std()),
                "kl_share": share.get(pid, {}).get("kl_share"),
            })
        changed = report.get("labels_changed")
        print(f"floor {bound}: {report.get('clamped_steps', 0)} of {report.get('kl_steps', '?')} KL steps floored; labels "
              f"differing from no floor: {by_hand} by hand, {changed} reported, of {lb.n_pairs}")
        if ref is not None:
            pa, pb = lb.segment_policy[lb.pair_a], lb.segment_policy[lb.pair_b]
            diff = lb.label != ref["labels"].label
            kinds = {}
            for i, j in sorted({tuple(sorted(x)) for x in zip(pa.tolist(), pb.tolist())}):
                sel = ((pa == i) & (pb == j)) | ((pa == j) & (pb == i))
                kinds[f"{ids[i]}|{ids[j]}"] = f"{int(diff[sel].sum())}/{int(sel.sum())}"
            print("    by policy pair: " + ", ".join(f"{k} {v}" for k, v in kinds.items()))
    print(f"{'floor':>6} {'policy':<22} {'min logσ*':>9} {'mean KL':>9} {'max KL':>9} {'max C':>9} "
          f"{'mean PR ± std':>21} {'KL share':>8}")
    for x in rows:
        print(f"{str(x['bound']):>6} {x['policy']:<22} {x['min_log_std']:9.2f} {x['mean_kl']:9.3g} {x['max_kl']:9.3g} "
              f"{x['max_C']:9.3g} {x['mean_pr']:10.3g} ± {x['std_pr']:<8.3g} {x['kl_share']:8.3f}")
    return {"rows": rows}


if __name__ == "__main__":
    main()
