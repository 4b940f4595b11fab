"""An oracle card: how a zoo was made and what its policies measure, as CARD.md and a learning-curve PNG.

``write_card(zoo_dir)`` reads only the zoo's own ``zoo.json`` and ``evals.jsonl`` (no
checkpoint is opened) and writes ``CARD.md`` and ``learning_curve.png`` beside them: the
training command and configuration, the demonstrations used, wall time, the selection rule,
every policy with its confirmed rate and episode count and whether it is on target, and the
screening/confirmation curve.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from pplkit.oracle.zoo import load_zoo, zoo_files
from pplkit.storage.atomic import atomic_output
from pplkit.storage.paths import refuse_overlap

CARD_FILE = "CARD.md"
CURVE_FILE = "learning_curve.png"


def read_evals(folder: Path) -> list[dict[str, Any]]:
    """The evaluation records of ``folder/evals.jsonl`` (the last attempt's record per step and phase wins)."""
    path = Path(folder) / "evals.jsonl"
    if not path.is_file():
        return []
    latest: dict[tuple[int, str], dict[str, Any]] = {}
    for line in path.read_text().splitlines():
        try:
            r = json.loads(line)
            latest[(int(r["step"]), str(r["phase"]))] = r
        except (ValueError, KeyError, TypeError):
            continue  # a line cut by a kill
    return [latest[k] for k in sorted(latest)]


def plot_learning_curve(folder: Path, out: Path, title: str) -> None:
    """Screens (dots), confirmations (squares) and the chosen policies (stars) against training steps."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    zoo = load_zoo(folder)
    evals = read_evals(folder)
    fig, ax = plt.subplots(figsize=(7, 3.6), dpi=110)
    for phase, style in (("screen", dict(marker=".", linestyle="-", alpha=0.6, label="screen")),
                         ("screen-dense", dict(marker="x", linestyle="none", alpha=0.8, label="screen (dense, at a jump)")),
                         ("confirm", dict(marker="s", linestyle="none", fillstyle="none", label="confirmed"))):
        pts = sorted((r["step"], r["value"]) for r in evals if r["phase"] == phase)
        if pts:
            ax.plot([p[0] for p in pts], [p[1] for p in pts], **style)
    chosen: dict[tuple[int, float], list[str]] = {}  # one label per point: the oracle is often a milestone too
    for e in zoo.entries:
        chosen.setdefault((e.train_step, e.success_rate), []).append(e.id.split("-")[-1])
    for (step, rate), names in chosen.items():
        ax.plot([step], [rate], marker="*", markersize=13, linestyle="none", color="crimson")
        ax.annotate(" / ".join(names), (step, rate), textcoords="offset points", xytext=(4, 4), fontsize=8)
    for t in zoo.meta.get("milestones", []):
        ax.axhline(t, color="grey", linewidth=0.6, linestyle=":")
    ax.set_xlabel("environment steps")
    ax.set_ylabel(zoo.meta.get("metric", "success_rate").replace("_", " "))
    ax.set_title(title, fontsize=10)
    ax.legend(fontsize=7, loc="lower right")
    fig.tight_layout()
    with atomic_output(out) as tmp:
        fig.savefig(tmp, format="png")
    plt.close(fig)


def card_text(folder: Path) -> str:
    """The CARD.md text of the zoo in ``folder``."""
    zoo = load_zoo(folder)
    m = zoo.meta
    # a hand-made or older zoo.json may lack any of these records, or hold something else there
    records: list[dict[str, Any]] = [m[k] if isinstance(m.get(k), dict) else {} for k in ("config", "selection", "demos", "versions")]
    cfg, sel, demos, versions = records
    lines = [f"# Oracle card: SAC on `{zoo.env.env_id}`", "",
             "A policy zoo made by `pplkit oracle train` (stable-baselines3 SAC"
             + (" with demonstrations in the replay buffer" if demos else "") + ")"
             + (", packed with `pplkit oracle pack` (optimizer state stripped; weights unchanged)" if m.get("packed") else "")
             + ". Its milestone checkpoints are the behaviour policies of the recipes; its oracle labels them.", "",
             "## How it was made", ""]
    commands = [c for c in (m.get("commands") or [m.get("command")]) if c]
    if len(commands) > 1:
        lines += ["The training run and its resumptions, in order:", ""]
    lines += ["```bash", *(commands or ["(command not recorded)"]), "```", ""]
    learn = m.get("learn_seconds")
    lines += [
        f"- SB3 {versions.get('stable_baselines3', '?')} SAC `MlpPolicy`, net {cfg.get('net')}, lr {cfg.get('lr')}, "
        f"batch {cfg.get('batch_size')}, learning starts {cfg.get('learning_starts')}, {cfg.get('threads')} torch thread(s), CPU, "
        f"seed {zoo.seed}.",
        (f"- {m['train_steps_done']:,} environment steps" if isinstance(m.get("train_steps_done"), int)
         else "- environment steps not recorded")
        + (" (stopped early: the oracle bar was confirmed)" if m.get("stopped_early") else "")
        + f"; {m.get('wall_time_s')} s wall in all" + (f", {learn:.0f} s in `learn`" if isinstance(learn, (int, float)) else "")
        + " (evaluations included).",
        "- Versions: " + ", ".join(f"{k} {v}" for k, v in sorted(versions.items())) + ".",
    ]
    if demos:
        noise = demos.get("noise")
        lines.append(
            f"- Demonstrations: {demos.get('source')} — {demos.get('episodes')} episodes, {demos.get('steps')} steps"
            + (f", action noise σ {noise} (split evenly)" if noise else "")
            + (f", env seed {demos.get('env_seed')}" if "env_seed" in demos else "")
            + (f", their success {demos.get('success_rate'):.2f}" if demos.get("success_rate") is not None else "")
            + f"; {demos.get('share')} of every minibatch drawn from them"
            + (
                f"; behaviour-cloning weight {cfg.get('demo_bc')} ({cfg.get('demo_bc_loss', 'mse')} loss)"
                if cfg.get("demo_bc")
                else ""
            )
            + ("; every online step also labelled with the scripted expert's action and cloned there (DAgger-style)"
               if cfg.get("expert_labels") else "")
            + "."
        )
    ev: dict[str, Any] = m["evaluation"] if isinstance(m.get("evaluation"), dict) else {}
    lines += [
        "",
        "## Evaluation and selection",
        "",
        f"Policy evaluated: {ev.get('policy')}; an episode stops at its first success: {ev.get('stop_at_first_success')}. "
        f"Every {cfg.get('eval_every')} steps a checkpoint is saved and screened with {ev.get('screen_episodes')} episodes "
        f"(env seeds from {ev.get('screen_env_seeds_from')}); "
        f"{'every ' + str(cfg.get('dense_every')) + ' steps' if cfg.get('dense_every') else 'between evaluations'}"
        f"{' up to step ' + format(cfg['dense_until'], ',') if cfg.get('dense_until') else ''} "
        "one more is saved and screened only where the screens jump over a target. Candidates are confirmed with "
        f"{ev.get('confirm_episodes')} other episodes (env seeds from {ev.get('confirm_env_seeds_from')}); "
        f"rule `{sel.get('rule')}`"
        + (
            f": the checkpoint whose confirmed success is nearest each target, on target within ±{sel.get('tolerance')}; "
            f"the oracle is the best confirmed checkpoint, on target at ≥ {sel.get('oracle_bar')}"
            if sel.get("rule") == "nearest"
            else ""
        )
        + f". {sel.get('checkpoints_saved')} checkpoints saved, {sel.get('checkpoints_screened')} screened, "
        f"{sel.get('checkpoints_confirmed')} confirmed."
        + (
            f" Each choice is then checked on {ev.get('heldout_episodes')} held-out episodes (env seeds from "
            f"{ev.get('heldout_env_seeds_from')}, a fresh block of {ev.get('heldout_block_stride')} seeds per "
            f"candidate), which played no part in choosing it; where a check misses, the next candidate by confirmed "
            f"success is checked on the next block, up to {ev.get('heldout_max_attempts')}. The held-out rate is the "
            "one to report."
            if ev.get("heldout_episodes")
            else " The choices were not checked on held-out episodes: the confirmed rate is biased toward its target."
        ),
        "",
        "## What is in the zoo",
        "",
        "| id | role | target | train step | confirmed success (ep) | held-out success (ep) | on target |",
        "|---|---|---|---|---|---|---|",
    ]
    for e in zoo.entries:
        verdict = e.on_target if e.on_target is not None else e.within_tolerance
        on = "—" if verdict is None else ("yes" if verdict else "**no**")
        held = "—" if e.heldout_rate is None else f"{e.heldout_rate:.3f} ({e.heldout_episodes})"
        lines.append(f"| `{e.id}` | {e.role} | {'—' if e.milestone is None else f'{e.milestone:g}'} | {e.train_step:,} | "
                     f"{e.success_rate:.3f} ({e.success_episodes}) | {held} | {on} |")
    if m.get("warnings"):
        lines += ["", "Warnings:", ""] + [f"- {w}" for w in m["warnings"]]
    lines += ["", f"![learning curve]({CURVE_FILE})", "",
              "Every evaluation is in `evals.jsonl`; checkpoint sha256s are in `zoo.json` (pplkit checks them before "
              "every load and reads checkpoints without unpickling).", ""]
    return "\n".join(lines)


def write_card(folder: Path | str) -> tuple[Path, Path]:
    """Write ``CARD.md`` and ``learning_curve.png`` into the zoo folder; returns their paths."""
    zoo = load_zoo(folder)
    folder = zoo.folder
    curve = folder / CURVE_FILE
    # the card belongs in the zoo folder, but never over a file zoo.json names (a checkpoint called CARD.md)
    refuse_overlap({"the card": [folder / CARD_FILE, curve]},
                   {"a file the zoo reads": [*zoo_files(zoo)[1:], folder / "evals.jsonl"]})
    plot_learning_curve(folder, curve, f"{zoo.env.env_id}: SAC oracle training")
    card = folder / CARD_FILE
    with atomic_output(card) as tmp:
        tmp.write_text(card_text(folder))
    return card, curve
