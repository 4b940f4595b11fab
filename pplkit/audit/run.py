"""``pplkit audit``: how right are a labels file's preferences? Ground truth from restored simulator states.

For a seeded sample of labelled pairs, every segment σ = (s_t0 … s_t0+L−1) gets its true
discounted advantage sum under the oracle policy π*. Meta-World's (and MuJoCo's) dynamics
are deterministic given the state, so Q(s_t, a_t) = r_t + γ V(s_t+1) with no expectation
over the next state, and the sum telescopes:

    G(σ) = Σ_{k<L} γ^k A(s_k, a_k) = Σ_{k<L} γ^k r_k + γ^L V(s_L) − V(s_0),

two Monte-Carlo values per segment (:mod:`pplkit.label.monte_carlo`) and the recorded
rewards. V is the task's value (reward only): G is the regret a teacher who knew π*'s true
values would use. The soft version G_soft (SAC's entropy-regularised V_soft) is computed from
the same rollouts; with the KL part of ``policy-regret`` (a function of the actor alone,
exact given the stored distributions) it is that score model's own ideal, and
G_soft − α Σ γ^k Ĥ(s_k) is ``advantage``'s (Ĥ the oracle's sampled entropy, the labeller's
own draws). Comparing a score with its own ideal measures the critic's error; comparing it
with G says whether its labels order segments as the task's regret does.

The rollouts run as units (one per episode) on an :class:`~pplkit.executor.Executor`; each
finished unit is journaled (``OUT/.audit.json.parts/``), so an interrupted audit continues
with ``--resume`` and computes only the missing units. The same seed gives the same numbers
whichever executor ran the units.
"""

from __future__ import annotations

import dataclasses
import json
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from pplkit._version import __version__
from pplkit.audit import stats
from pplkit.audit.config import AuditConfig
from pplkit.errors import PplkitError
from pplkit.executor import Executor, LocalExecutor, ProcessExecutor, Unit
from pplkit.label.monte_carlo import (
    STREAM_PAIRS,
    UNIT_EXPECTED,
    ActorWeights,
    States,
    StateValues,
    run_value_job,
    segment_states,
    state_values,
    value_jobs,
)
from pplkit.label.oracle_input import oracle_inputs
from pplkit.storage.atomic import check_output_folder, replace_via_temp
from pplkit.storage.paths import refuse_overlap
from pplkit.storage.views import gather

AUDIT_FILE = "audit.json"
AUDIT_FORMAT = 1
RESOLVED_SIGMAS = 2.0  # a pair's truth is "resolved" when |ΔG| exceeds this many Monte-Carlo standard errors
ProgressFn = Callable[[int, int], None]


@dataclasses.dataclass
class AuditResult:
    """What :func:`audit_labels` wrote and found.

    ``report``: the content of ``audit.json``; ``segments`` / ``pairs``: the per-segment and
    per-pair tables (also ``segments.csv`` / ``pairs.csv``); ``plots``: the PNG files;
    ``env_steps``: env steps this run took (0 when every unit came from the journal).
    """

    out: Path
    report: dict[str, Any]
    segments: pd.DataFrame
    pairs: pd.DataFrame
    plots: list[Path]
    env_steps: int
    units_run: int
    units_total: int
    seconds: float


def _sample_pairs(labels: Any, n: int, seed: int) -> np.ndarray:
    """Rows of ``pairs/*`` to audit: ``n`` of the non-tie pairs, seeded, without replacement, sorted."""
    candidates = np.flatnonzero(np.asarray(labels.label) != 0.5)
    if n > candidates.size:
        raise PplkitError(f"--pairs {n}: the labels hold only {candidates.size} pairs that are not ties",
                          f"pass --pairs {candidates.size} or fewer")
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), STREAM_PAIRS]))
    return np.sort(rng.choice(candidates, size=n, replace=False))


def _entropy_sums(oracle: Any, r: Any, starts: np.ndarray, L: int, gamma: float, provenance: dict[str, Any]) -> np.ndarray:
    """α Σ_k γ^k Ĥ(s_k) per segment, with the labeller's own draws (its seed and N): the entropy part of the scores."""
    from pplkit.label.critic import CriticConfig, evaluate_values

    scores = provenance.get("scores", {})
    seed = int(provenance.get("seeds", {}).get("seed", 0))
    cfg = CriticConfig(gamma=gamma, value_samples=int(scores.get("value_samples", 64)), seed=seed)
    rows = (starts[:, None] + np.arange(L)[None, :]).reshape(-1)
    distinct, inverse = np.unique(rows, return_inverse=True)
    obs = np.asarray(gather(r.observations, distinct), np.float32)
    act = np.zeros((len(distinct), int(oracle.model.action_space.shape[0])), np.float32)
    _q, v, _vv, v_soft, _vs = evaluate_values(oracle.model, oracle.alpha, obs, act, np.arange(len(distinct)), cfg,
                                              noise_keys=distinct.astype(np.int64))
    alpha_h = (v_soft - v)  # V_soft − V = α Ĥ
    per_step = alpha_h[inverse].reshape(len(starts), L)
    return -(per_step * gamma ** np.arange(L)[None, :]).sum(axis=1)  # the (negative) entropy part


def _manifest(rollouts_sha: str, oracle_sha: str, actor_sha: str, alpha: float, gamma: float, keys: np.ndarray,
              config: AuditConfig) -> dict[str, Any]:
    """What the values of a state depend on (the journal's and values.npz's fingerprint); ``states_sha256``
    (which states) only matters to a journal."""
    import hashlib

    return {"format": AUDIT_FORMAT, "args": {
        "rollouts_sha256": rollouts_sha, "oracle_sha256": oracle_sha, "actor_sha256": actor_sha, "alpha": alpha,
        "gamma": gamma, "rollouts": config.rollouts, "horizon": config.horizon, "seed": config.seed,
        "bootstrap_samples": config.bootstrap_samples,
        "states_sha256": hashlib.sha256(np.ascontiguousarray(keys, np.int64).tobytes()).hexdigest()}}


VALUES_FILE = "values.npz"
# The files an audit replaces in its --out folder (the plots too, named by score model).
AUDIT_FILES = (AUDIT_FILE, "segments.csv", "pairs.csv", VALUES_FILE, f".{AUDIT_FILE}.parts")
_VALUE_KEYS = ("keys", "v_hard", "var_hard", "v_soft", "var_soft")


def _reused_values(folder: Path, manifest: dict[str, Any]) -> dict[int, tuple[float, float, float, float]]:
    """State key → (V, Var V̂, V_soft, Var V̂_soft) from an earlier audit's values.npz, checked against ``manifest``."""
    path = folder / VALUES_FILE
    try:
        with np.load(path, allow_pickle=False) as data:
            arrays = {k: data[k] for k in (*_VALUE_KEYS, "manifest")}
        old = json.loads(str(arrays["manifest"]))
    except (OSError, ValueError, KeyError) as exc:
        raise PplkitError(f"--reuse {folder}: no readable {VALUES_FILE} there ({exc})",
                          "pass the --out folder of a finished pplkit audit") from exc
    want = {k: v for k, v in manifest["args"].items() if k != "states_sha256"}
    have = {k: v for k, v in old.get("args", {}).items() if k != "states_sha256"}
    if want != have:
        changed = sorted(k for k in set(want) | set(have) if want.get(k) != have.get(k))
        raise PplkitError(f"--reuse {folder}: that audit's values were made with other inputs ({', '.join(changed)})",
                          "reuse an audit of the same rollouts with the same oracle, --rollouts, --horizon and --seed")
    keys = np.asarray(arrays["keys"], np.int64)
    cols = [np.asarray(arrays[k], np.float64) for k in _VALUE_KEYS[1:]]
    if any(c.shape != keys.shape or not np.all(np.isfinite(c)) for c in cols):
        raise PplkitError(f"--reuse {folder}: {VALUES_FILE} is damaged", "rerun that audit")
    v_hard, var_hard, v_soft, var_soft = cols
    return {int(k): (float(v_hard[i]), float(var_hard[i]), float(v_soft[i]), float(var_soft[i])) for i, k in enumerate(keys)}


def _group(policies: list[str], pa: np.ndarray, pb: np.ndarray) -> np.ndarray:
    """Each pair's policy group: ``p`` when both segments are p's, else ``p | q`` (ids sorted)."""
    out = []
    for a, b in zip(pa, pb):
        x, y = sorted((policies[a], policies[b]))
        out.append(x if x == y else f"{x} | {y}")
    return np.array(out, dtype=object)


def audit_labels(labels_path: Path | str, oracle: Any, out: Path | str, config: AuditConfig, *,
                 rollouts_path: Path | str | None = None, inputs: dict[str, Path | str | None] | None = None,
                 executor: Executor | None = None, progress: ProgressFn | None = None,
                 reuse: Path | str | None = None, command: str | None = None) -> AuditResult:
    """Audit a labels (or dataset) file against Monte-Carlo ground truth under ``oracle``; write ``out/``.

    Args:
        labels_path: a labels file (its rollouts found from its provenance, or ``rollouts_path``)
            or a dataset file (self-contained).
        oracle: a loaded oracle (:func:`pplkit.oracle.zoo_models.load_oracle`) of the rollouts' task;
            its actor is π*, its critic bootstraps the rollouts' last states.
        out: the folder for audit.json, segments.csv, pairs.csv and the plots.
        config: the audit's options (checked here).
        inputs: further inputs the output must not overwrite (e.g. the zoo folder).
        executor: runs the rollout units (default: ``config.processes`` local processes, or this process).
        progress: ``progress(env_steps_done, env_steps_total)``.
        reuse: the folder of an earlier audit of the same rollouts with the same oracle, K, H
            and seed: the values of the states it holds (its ``values.npz``) are taken, not rolled
            out again (how raw and refit labels of one dataset are audited against one truth).
    """
    from pplkit.export.source import load_source

    t0 = time.perf_counter()
    out = check_output_folder(Path(out))
    labels_path = Path(labels_path)
    named = {"the labels file": labels_path, "the rollouts file": rollouts_path, "the oracle it reads": oracle_inputs(oracle),
             **(inputs or {})}
    written = [out / name for name in AUDIT_FILES]
    refuse_overlap({"--out": written}, named, into={"--out": out})
    source = load_source(labels_path, rollouts_path, lazy=True)
    refuse_overlap({"--out": written}, {"the rollouts file the labels were made from": source.rollouts_path})
    r, labels = source.rollouts, source.labels
    if r.sim_state is None or not r.sim_state_spec:
        raise PplkitError(f"rollouts {source.rollouts_path} store no simulator states, so no step can be restored",
                          "record them again with pplkit record (it stores steps/sim_state by default; "
                          "--no-sim-state drops them); only MuJoCo envs have them")
    env_id = getattr(oracle.env, "env_id", None)
    if env_id is not None and env_id != r.env.env_id:
        raise PplkitError(f"oracle {oracle.id!r} is of {env_id}, the rollouts are of {r.env.env_id}",
                          "audit with the oracle of the task the rollouts were recorded on")
    from pplkit.label.scores import check_oracle_spaces

    check_oracle_spaces(oracle.model, r)
    actor = ActorWeights.from_model(oracle.model)
    if actor is None:
        raise PplkitError(f"oracle {oracle.id!r} has an actor the audit cannot run in numpy (not a plain MLP)",
                          "audit an SB3 SAC with the default feature extractor")
    provenance = labels.provenance
    gamma = float(provenance.get("scores", {}).get("gamma", provenance.get("config", {}).get("gamma", 0.99)))
    L = int(labels.length)
    pair_rows = _sample_pairs(labels, config.pairs, config.seed)
    pa = np.asarray(labels.pair_a, np.int64)[pair_rows]
    pb = np.asarray(labels.pair_b, np.int64)[pair_rows]
    segs, inv = np.unique(np.concatenate([pa, pb]), return_inverse=True)
    ia, ib = inv[:len(pa)], inv[len(pa):]
    starts = np.asarray(labels.segment_step_index, np.int64)[segs]
    states = segment_states(r, starts, L)
    manifest = _manifest(source.rollouts_sha256, oracle.sha256, actor.sha256(), float(oracle.alpha), gamma,
                         states.keys, config)
    known = _reused_values(Path(reuse), manifest) if reuse is not None else {}
    jobs = value_jobs(r, states, actor, float(oracle.alpha), gamma, config, skip=set(known))
    total_steps = sum(j.env_steps for j in jobs)

    from pplkit.record.journal import Journal

    out.mkdir(exist_ok=True)
    results: dict[int, dict[str, np.ndarray]] = {}
    env_steps = 0
    with Journal.open(out / AUDIT_FILE, manifest, resume=config.resume, activity="auditing", items="units") as journal:
        for (_p, u), path in sorted(journal.completed().items()):
            arrays = journal.load(path, UNIT_EXPECTED) if u < len(jobs) else None
            if arrays is not None and np.array_equal(arrays["keys"], jobs[u].keys):
                results[u] = arrays
        done_steps = sum(jobs[u].env_steps for u in results)
        if progress is not None:
            progress(done_steps, total_steps)
        todo = [j for j in jobs if j.unit not in results]

        def keep(i: int, arrays: dict[str, np.ndarray]) -> None:
            nonlocal done_steps, env_steps
            job = todo[i]
            journal.append(0, job.unit, arrays)
            results[job.unit] = arrays
            done_steps += job.env_steps
            env_steps += int(arrays["env_steps"])
            if progress is not None:
                progress(done_steps, total_steps)

        if todo:
            own = executor is None
            ex = executor or (ProcessExecutor(config.processes) if config.processes > 1 else LocalExecutor())
            try:
                units = [Unit(f"audit unit {j.unit} (episode {int(states.episode[np.searchsorted(states.keys, j.keys[0])])})",
                              run_value_job, (j,)) for j in todo]
                ex.run(units, on_result=keep)
            finally:
                if own:
                    ex.close()
        values = state_values(oracle, states, jobs, results, known, gamma, config)
        report, seg_table, pair_table = _assess(r, labels, oracle, source, states, values, segs, starts, ia, ib,
                                                pair_rows, gamma, config)
        report["inputs"]["command"] = command
        report["inputs"]["reused_states"] = {"from": str(reuse) if reuse is not None else None, "states": len(known)}
        report["truth"]["restore_max_abs_error"] = values.restore_error
        report["truth"]["restore_checked"] = values.restore_checked
        plots = _write(out, report, seg_table, pair_table, values, manifest, states.keys)
        journal.remove()
    report["run"] = {"env_steps": env_steps, "seconds": time.perf_counter() - t0}
    return AuditResult(out=out, report=report, segments=seg_table, pairs=pair_table, plots=plots, env_steps=env_steps,
                       units_run=len(todo), units_total=len(jobs), seconds=time.perf_counter() - t0)


def _assess(r: Any, labels: Any, oracle: Any, source: Any, states: States, values: StateValues, segs: np.ndarray,
            starts: np.ndarray, ia: np.ndarray, ib: np.ndarray, pair_rows: np.ndarray, gamma: float,
            config: AuditConfig) -> tuple[dict[str, Any], pd.DataFrame, pd.DataFrame]:
    """Values per state → truth per segment → agreement per score model; the report and two tables."""
    K = config.rollouts
    L = int(labels.length)
    n = len(states.keys)
    v_hard, var_hard, v_soft, var_soft = values.v_hard, values.var_hard, values.v_soft, values.var_soft
    rewards = np.asarray(gather(r.rewards, (starts[:, None] + np.arange(L)[None, :]).reshape(-1)), np.float64)
    disc = gamma ** np.arange(L)
    partial = (rewards.reshape(len(starts), L) * disc[None, :]).sum(axis=1)
    gL = gamma ** L
    f, la = states.first, states.last
    truth = partial + gL * v_hard[la] - v_hard[f]
    truth_se = np.sqrt(var_hard[f] + gL ** 2 * var_hard[la])
    truth_soft = partial + gL * v_soft[la] - v_soft[f]
    truth_soft_se = np.sqrt(var_soft[f] + gL ** 2 * var_soft[la])

    policies = [p.id for p in labels.policies]
    seg_policy = np.asarray(labels.segment_policy, np.int64)[segs]
    seg_start = np.asarray(labels.segment_start, np.int64)[segs]
    scores = {m: np.asarray(v, np.float64)[segs] for m, v in labels.scores.items()}
    own: dict[str, tuple[np.ndarray, str]] = {}
    parts = {name: np.asarray(v, np.float64)[segs] for name, v in getattr(labels, "score_parts", {}).items()}
    if "advantage" in scores or "policy-regret" in scores:
        if "policy-regret.entropy" in parts:  # the labeller stored the parts (label definitions 3)
            entropy_part = parts["policy-regret.entropy"]
        else:  # older files: recompute −α Σ γ^k Ĥ with the labeller's own draws
            entropy_part = _entropy_sums(oracle, r, starts, L, gamma, labels.provenance)
        if "advantage" in scores:
            own["advantage"] = (truth_soft + entropy_part, "G_soft − α Σ γ^k Ĥ")
        if "policy-regret.kl" in parts:
            kl_part = parts["policy-regret.kl"] + parts.get("policy-regret.kl_tail", 0.0)
        elif "policy-regret" in scores and "advantage" in scores:
            kl_part = scores["policy-regret"] - scores["advantage"] - entropy_part
        else:
            kl_part = None
        if "policy-regret" in scores and kl_part is not None:
            own["policy-regret"] = (truth_soft + kl_part, "G_soft + the score's KL part (recorded future and tail)")
    seg_table = pd.DataFrame({"segment": segs, "episode": np.asarray(labels.segment_episode, np.int64)[segs],
                              "start": seg_start, "policy": [policies[p] for p in seg_policy], "truth": truth,
                              "truth_se": truth_se, "truth_soft": truth_soft, "truth_soft_se": truth_soft_se,
                              **{f"score:{m}": s for m, s in scores.items()},
                              **{f"own_truth:{m}": t for m, (t, _) in own.items()}})
    d_truth = truth[ia] - truth[ib]
    d_se = np.sqrt(truth_se[ia] ** 2 + truth_se[ib] ** 2)
    resolved = np.abs(d_truth) > RESOLVED_SIGMAS * d_se
    groups = _group(policies, seg_policy[ia], seg_policy[ib])
    stored_label = np.asarray(labels.label, np.float64)[pair_rows]
    label_score = labels.label_score
    pair_table = pd.DataFrame({"pair": pair_rows, "a": segs[ia], "b": segs[ib], "group": groups, "label": stored_label,
                               "truth_delta": d_truth, "truth_delta_se": d_se, "resolved": resolved})
    flip = labels.flip_probability
    models: dict[str, Any] = {}
    for m, s in scores.items():
        d_s = s[ia] - s[ib]
        correct = np.sign(d_s) == np.sign(d_truth)
        pair_table[f"agree:{m}"] = correct
        entry: dict[str, Any] = {
            "agreement": {"all": stats.agreement(correct), "resolved": stats.agreement(correct[resolved]),
                          "by_group": {g: stats.agreement(correct[resolved & (groups == g)]) for g in sorted(set(groups))}},
            "spearman": {"all": stats.spearman(s, truth),
                         **{policies[p]: stats.spearman(s[seg_policy == p], truth[seg_policy == p]) for p in np.unique(seg_policy)}},
            "error": {"all": stats.error_trend(s - truth, seg_start),
                      **{policies[p]: stats.error_trend((s - truth)[seg_policy == p], seg_start[seg_policy == p])
                         for p in np.unique(seg_policy)}},
            "calibration": stats.calibration(np.abs(d_s[resolved]), correct[resolved]),
        }
        if m in own:
            t_own, formula = own[m]
            d_own = t_own[ia] - t_own[ib]
            own_se = np.sqrt(truth_soft_se[ia] ** 2 + truth_soft_se[ib] ** 2)
            ok = np.abs(d_own) > RESOLVED_SIGMAS * own_se
            correct_own = np.sign(d_s) == np.sign(d_own)
            pair_table[f"agree_own:{m}"] = correct_own
            entry["own_truth"] = {"formula": formula, "agreement_resolved": stats.agreement(correct_own[ok]),
                                  "spearman": stats.spearman(s, t_own),
                                  "error": stats.error_trend(s - t_own, seg_start)}
        if m == label_score:
            lab = stored_label
            entry["stored_label_agreement_resolved"] = stats.agreement(((lab == 1.0) == (d_truth > 0))[resolved])
            if flip is not None:
                entry["stored_flip_probability"] = {
                    "mean": float(np.mean(np.asarray(flip)[pair_rows])),
                    "covers": "the Monte-Carlo noise of V only, not the critic's error (compare the agreement above)"}
        models[m] = entry
    report: dict[str, Any] = {
        "format": AUDIT_FORMAT, "pplkit_version": __version__,
        "inputs": {"labels": {"path": str(source.labels_path), "content_sha256": source.labels_sha256},
                   "rollouts": {"path": str(source.rollouts_path), "content_sha256": source.rollouts_sha256},
                   "oracle": {"id": oracle.id, "sha256": oracle.sha256, "alpha": float(oracle.alpha)},
                   "labels_oracle": labels.provenance.get("oracle", {})},
        "config": dataclasses.asdict(config),
        "truth": {"definition": "G = Σ_{k<L} γ^k r_k + γ^L V(s_L) − V(s_0), V = π*'s Monte-Carlo value of the reward",
                  "gamma": gamma, "segment_length": L, "rollouts": K, "horizon": config.horizon,
                  "tail_weight": gamma ** config.horizon, "time_limit": "ignored: rollouts run H steps past any state",
                  "states": int(n), "states_terminal": int(states.zero.sum()),
                  "mc_se": {"median": float(np.median(truth_se)), "mean": float(np.mean(truth_se))},
                  "abs_delta": {"median": float(np.median(np.abs(d_truth)))}},
        "critic": _critic_check(r, oracle, states, values, policies, gamma, config),
        "pairs": {"audited": int(len(pair_rows)), "resolved": int(resolved.sum()), "resolved_sigmas": RESOLVED_SIGMAS,
                  "segments": int(len(segs)), "label_score": label_score},
        "models": models,
    }
    return report, seg_table, pair_table


def _critic_check(r: Any, oracle: Any, states: States, values: StateValues, policies: list[str], gamma: float,
                  config: AuditConfig) -> dict[str, Any]:
    """The audit oracle's critic against the Monte-Carlo values at the audited states, per behaviour policy.

    V_soft,critic(s) = (1/N) Σ_i [Q(s, a_i) − α log π*(a_i|s)] (N = 64) against V̂_soft(s): the
    critic's own error where the labels read it (mean error, RMSE, Spearman ρ over states).
    """
    from pplkit.label.critic import CriticConfig, evaluate_values

    T = r.n_steps
    live = ~states.zero
    keys = states.keys[live]
    rows = np.minimum(keys, T - 1)
    obs = np.asarray(gather(r.observations, rows), np.float32)
    after = keys >= T
    if after.any():
        obs[after] = np.asarray(r.final_observation)[keys[after] - T]
    act = np.zeros((len(keys), int(oracle.model.action_space.shape[0])), np.float32)
    cfg = CriticConfig(gamma=gamma, value_samples=64, seed=config.seed)
    _q, _v, _vv, v_soft, _vs = evaluate_values(oracle.model, oracle.alpha, obs, act, np.arange(len(keys)), cfg,
                                               noise_keys=keys.astype(np.int64))
    mc = values.v_soft[live]
    policy = np.asarray(r.episode_policy, np.int64)[states.episode[live]]
    out: dict[str, Any] = {"what": "V_soft of the audit oracle's critic (N = 64) − Monte-Carlo V̂_soft at the audited states"}
    for name, sel in [("all", np.ones(len(keys), bool))] + [(policies[p], policy == p) for p in np.unique(policy)]:
        err = v_soft[sel] - mc[sel]
        out[name] = {"states": int(sel.sum()), "mean_error": float(err.mean()), "rmse": float(np.sqrt(np.mean(err ** 2))),
                     "mc_mean": float(mc[sel].mean()), "spearman": stats.spearman(v_soft[sel], mc[sel])}
    return out


def _write(out: Path, report: dict[str, Any], seg_table: pd.DataFrame, pair_table: pd.DataFrame, values: StateValues,
           manifest: dict[str, Any], keys: np.ndarray) -> list[Path]:
    from pplkit.audit.plots import plot_audit

    with replace_via_temp(out / VALUES_FILE) as tmp, open(tmp, "wb") as handle:
        np.savez(handle, keys=np.asarray(keys, np.int64), v_hard=values.v_hard, var_hard=values.var_hard,
                 v_soft=values.v_soft, var_soft=values.var_soft, manifest=np.array(json.dumps(manifest, sort_keys=True)))

    for name, table in (("segments.csv", seg_table), ("pairs.csv", pair_table)):
        with replace_via_temp(out / name) as tmp:
            table.to_csv(tmp, index=False)
    plots = plot_audit(seg_table, out)
    with replace_via_temp(out / AUDIT_FILE) as tmp:  # last: audit.json means the folder is complete
        tmp.write_text(json.dumps(report, indent=1, sort_keys=True, default=_json_default) + "\n")
    return plots


def _json_default(value: Any) -> Any:
    if isinstance(value, (np.integer,)):
        return int(value)
    if isinstance(value, (np.floating,)):
        return float(value)
    if isinstance(value, np.ndarray):
        return value.tolist()
    raise TypeError(f"not JSON: {type(value)}")


__all__ = ["AUDIT_FILE", "AuditResult", "audit_labels"]
