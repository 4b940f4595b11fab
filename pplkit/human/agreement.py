"""How well each score model agrees with people: agreement rates, Bradley–Terry fits, and κ.

Pure numpy functions of arrays (each checked against hand-computed values in
``tests/test_agree.py``), and :func:`agreement_table`, which puts them together for
``pplkit agree``. Conventions:

* an *outcome* is a person's answer as P(a ≻ b): 1 (a better), 0 (b better), 0.5 (equally
  good); "can't tell" (``unsure``) answers carry no preference and are left out everywhere;
* ``delta (n,)`` is a score model's S_a − S_b on the answered pairs.

**Agreement** of a model: the share of the decisive answers (a or b) whose side the model
prefers too (ΔS > 0 for a, ΔS < 0 for b); a model tie (ΔS = 0) counts as no agreement.
Its 95% interval is Wilson's (:func:`pplkit.audit.stats.wilson_interval`).

**Bradley–Terry fit**: P(a ≻ b) = σ(ΔS/τ) with the temperature τ > 0 fitted to people's
answers by maximum likelihood, ties counted as half a win each way:
ℓ(β) = Σ_i [y_i log σ(β Δ_i) + (1 − y_i) log σ(−β Δ_i)], β = 1/τ ≥ 0. ℓ is concave in β, so
the maximiser is the root of ℓ'(β) = Σ_i Δ_i (y_i − σ(β Δ_i)), found by bisection
(:func:`fit_temperature`). β = 0 (τ = ∞, every answer a coin flip: ℓ = n log ½) when the
model's ranking does not help at all; β = ∞ (τ = 0) when every decisive answer agrees with
the model and no tie is against it. Compare models by ℓ / n (nats per answer) or by the
likelihood ratio to the coin, ℓ − n log ½, higher = better (Knox et al.'s comparison of
partial return and regret).

**Inter-annotator agreement** on pairs several people answered: Cohen's κ for two
annotators (:func:`cohen_kappa`), Fleiss' κ for more (:func:`fleiss_kappa`, with the number
of raters allowed to vary per pair), over the categories a, b, equal.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from pplkit.audit.stats import wilson_interval
from pplkit.errors import PplkitError
from pplkit.label.preferences import sigmoid

OUTCOME = {"a": 1.0, "b": 0.0, "equal": 0.5}
KAPPA_CATEGORIES = ("a", "b", "equal")
LOG_HALF = math.log(0.5)


def log_sigmoid(x: np.ndarray) -> np.ndarray:
    """log σ(x) = −log(1 + e^−x), float64, without overflow for large |x|."""
    x = np.asarray(x, dtype=np.float64)
    return np.minimum(x, 0.0) - np.log1p(np.exp(-np.abs(x)))


def bt_log_likelihood(delta: np.ndarray, outcome: np.ndarray, beta: float) -> float:
    """ℓ(β) = Σ y log σ(βΔ) + (1 − y) log σ(−βΔ) of answers ``outcome (n,)`` under ``delta (n,)``; β may be ∞."""
    delta = np.asarray(delta, dtype=np.float64)
    y = np.asarray(outcome, dtype=np.float64)
    if math.isinf(beta):
        # the limit: a term is 0 where the answer sides with the sign, −∞ where any weight goes against it
        with np.errstate(invalid="ignore"):
            against = ((y < 1) & (delta > 0)) | ((y > 0) & (delta < 0))
        if against.any():
            return -math.inf
        return float(np.sum(delta == 0) * LOG_HALF)
    z = beta * delta
    return float(np.sum(y * log_sigmoid(z) + (1.0 - y) * log_sigmoid(-z)))


def _score(delta: np.ndarray, y: np.ndarray, beta: float) -> float:
    """ℓ'(β) = Σ Δ (y − σ(βΔ)): decreasing in β (ℓ is concave)."""
    return float(np.sum(delta * (y - sigmoid(beta * delta))))


def fit_temperature(delta: np.ndarray, outcome: np.ndarray) -> dict[str, float]:
    """Maximum-likelihood Bradley–Terry temperature of answers ``outcome (n,)`` ∈ {0, ½, 1} given ``delta (n,)``.

    Returns ``{"n", "tau", "beta", "log_likelihood", "per_answer", "vs_coin"}``: τ = 1/β
    (``inf`` when β = 0, ``0`` when β = ∞), ℓ at the optimum, ℓ / n, and ℓ − n log ½ (≥ 0).
    NaN everywhere for n = 0.
    """
    delta = np.asarray(delta, dtype=np.float64)
    y = np.asarray(outcome, dtype=np.float64)
    n = int(delta.size)
    if n == 0:
        return {"n": 0, "tau": math.nan, "beta": math.nan, "log_likelihood": math.nan, "per_answer": math.nan,
                "vs_coin": math.nan}
    beta: float
    if _score(delta, y, 0.0) <= 0.0:
        beta = 0.0
    elif math.isfinite(bt_log_likelihood(delta, y, math.inf)):
        beta = math.inf  # separable: every answer sides with the model's sign
    else:
        scale = float(np.median(np.abs(delta[delta != 0])))
        lo, hi = 0.0, 1.0 / scale
        while _score(delta, y, hi) > 0.0:
            lo, hi = hi, 2.0 * hi
        for _ in range(200):
            mid = 0.5 * (lo + hi)
            if _score(delta, y, mid) > 0.0:
                lo = mid
            else:
                hi = mid
            if hi - lo <= 1e-13 * hi:
                break
        beta = 0.5 * (lo + hi)
    ll = bt_log_likelihood(delta, y, beta)
    tau = math.inf if beta == 0.0 else (0.0 if math.isinf(beta) else 1.0 / beta)
    return {"n": n, "tau": tau, "beta": beta, "log_likelihood": ll, "per_answer": ll / n, "vs_coin": ll - n * LOG_HALF}


def model_agreement(delta: np.ndarray, outcome: np.ndarray) -> dict[str, Any]:
    """Agreement of the model's side (sign of ``delta``) with the decisive answers among ``outcome``.

    ``{"n", "agree", "rate", "ci95": [lo, hi], "model_ties"}``: ties of people (0.5) are left
    out; ``model_ties`` counts decisive answers where ΔS = 0 (counted as not agreeing).
    """
    delta = np.asarray(delta, dtype=np.float64)
    y = np.asarray(outcome, dtype=np.float64)
    decisive = y != 0.5
    d, yy = delta[decisive], y[decisive]
    agree = ((yy == 1.0) & (d > 0)) | ((yy == 0.0) & (d < 0))
    n, k = int(d.size), int(agree.sum())
    lo, hi = wilson_interval(k, n)
    return {"n": n, "agree": k, "rate": k / n if n else math.nan, "ci95": [lo, hi], "model_ties": int(np.sum(d == 0))}


def cohen_kappa(x: Sequence[str], y: Sequence[str], categories: Sequence[str] = KAPPA_CATEGORIES) -> float:
    """Cohen's κ = (p_o − p_e) / (1 − p_e) of two raters' labels ``x``, ``y`` of the same items.

    p_o: the share of items they label alike; p_e = Σ_c p_x(c) p_y(c), chance agreement from
    each rater's own label shares. NaN for no items; 1 when p_e = 1 and they agree.
    """
    if len(x) != len(y):
        raise ValueError("cohen_kappa: both raters must label the same items")
    n = len(x)
    if n == 0:
        return math.nan
    index = {c: i for i, c in enumerate(categories)}
    table = np.zeros((len(categories), len(categories)))
    for a, b in zip(x, y):
        table[index[a], index[b]] += 1
    p_o = float(np.trace(table)) / n
    p_e = float(np.sum(table.sum(axis=1) * table.sum(axis=0))) / (n * n)
    if p_e >= 1.0:
        return 1.0 if p_o >= 1.0 else math.nan
    return (p_o - p_e) / (1.0 - p_e)


def fleiss_kappa(counts: np.ndarray) -> float:
    """Fleiss' κ of ``counts (items, categories)``: how many raters put item i in category j.

    Items may have different numbers of raters n_i ≥ 2 (items with fewer are dropped):
    P_i = (Σ_j n_ij² − n_i) / (n_i (n_i − 1)), P̄ their mean, p_j = Σ_i n_ij / Σ_i n_i,
    P_e = Σ_j p_j², κ = (P̄ − P_e) / (1 − P_e). NaN without items.
    """
    counts = np.asarray(counts, dtype=np.float64)
    n_i = counts.sum(axis=1) if counts.size else np.zeros(0)
    keep = n_i >= 2
    counts, n_i = counts[keep], n_i[keep]
    if len(counts) == 0:
        return math.nan
    p_i = (np.sum(counts * counts, axis=1) - n_i) / (n_i * (n_i - 1))
    p_bar = float(np.mean(p_i))
    p_j = counts.sum(axis=0) / n_i.sum()
    p_e = float(np.sum(p_j * p_j))
    if p_e >= 1.0:
        return 1.0 if p_bar >= 1.0 else math.nan
    return (p_bar - p_e) / (1.0 - p_e)


def canonical(pair_key: str, choice: str) -> tuple[str, str]:
    """The pair ``'A|B'`` in sorted order with the choice re-expressed for that order (a ↔ b when swapped)."""
    left, sep, right = pair_key.partition("|")
    if sep and right < left:
        return f"{right}|{left}", {"a": "b", "b": "a"}.get(choice, choice)
    return pair_key, choice


def inter_annotator(pair_keys: Sequence[str], annotators: Sequence[str], choices: Sequence[str]) -> dict[str, Any]:
    """κ between people on the pairs at least two of them answered (a, b, equal; unsure left out).

    A pair shown the other way round (b | a) counts as the same pair. An annotator's last answer
    to a pair counts. Returns ``{"annotators", "shared_pairs", "method", "kappa"}``: Cohen's κ for
    two annotators, Fleiss' κ for three or more, ``method`` ``"none"`` (κ NaN) with fewer than two.
    """
    last: dict[tuple[str, str], str] = {}
    for key, who, choice in zip(pair_keys, annotators, choices):
        if choice not in KAPPA_CATEGORIES:
            continue
        k, c = canonical(str(key), str(choice))
        last[(k, str(who))] = c
    people = sorted({who for _, who in last})
    by_pair: dict[str, dict[str, str]] = {}
    for (k, who), c in last.items():
        by_pair.setdefault(k, {})[who] = c
    shared = {k: v for k, v in by_pair.items() if len(v) >= 2}
    out: dict[str, Any] = {"annotators": len(people), "shared_pairs": len(shared), "method": "none", "kappa": math.nan}
    if len(people) < 2 or not shared:
        return out
    if len(people) == 2:
        a, b = people
        both = [v for v in shared.values() if a in v and b in v]
        out.update(method="cohen", kappa=cohen_kappa([v[a] for v in both], [v[b] for v in both]))
        return out
    index = {c: i for i, c in enumerate(KAPPA_CATEGORIES)}
    counts = np.zeros((len(shared), len(KAPPA_CATEGORIES)))
    for row, v in enumerate(shared.values()):
        for c in v.values():
            counts[row, index[c]] += 1
    out.update(method="fleiss", kappa=fleiss_kappa(counts))
    return out


def agreement_table(delta_by_model: Mapping[str, np.ndarray], outcome: np.ndarray) -> list[dict[str, Any]]:
    """One row per score model: its agreement (:func:`model_agreement`) and BT fit (:func:`fit_temperature`).

    ``delta_by_model[name] (n,)`` ΔS of each answer's pair (NaN where the model has no score:
    those answers are left out of that model's row); ``outcome (n,)`` ∈ {0, ½, 1}.
    """
    y = np.asarray(outcome, dtype=np.float64)
    rows = []
    for name, delta in delta_by_model.items():
        d = np.asarray(delta, dtype=np.float64)
        have = np.isfinite(d)
        rows.append({"model": name, "answers": int(have.sum()), "agreement": model_agreement(d[have], y[have]),
                     "bradley_terry": fit_temperature(d[have], y[have])})
    return rows


# ---------------------------------------------------------------------------- pplkit agree

# The score models of Knox et al.'s question and pplkit's, in the order the table lists them.
MODEL_ORDER = ("reward", "advantage", "advantage-td", "policy-regret", "mc-advantage")


def _segment_index(labels: Any) -> dict[tuple[int, int, int], int]:
    return {(int(e), int(s), int(n)): i for i, (e, s, n) in
            enumerate(zip(labels.segment_episode, labels.segment_start, labels.segment_length))}


def score_segments(human: Any, names: Sequence[str], oracle: Any, rollouts: Path, *, gamma: float = 0.99, seed: int = 0,
                   value_samples: int = 64) -> dict[str, np.ndarray]:
    """Score models ``names`` of the segments of labels ``human``, ``(K,)`` each, by the label stage's code.

    :func:`pplkit.label.scores.compute_scores` with ``pplkit label``'s settings (``gamma``, the
    seed of the sampled actions, N = ``value_samples``): the same seed and N give the numbers
    ``pplkit label`` computes for these segments. ``oracle`` is needed for critic models.
    """
    from pplkit.label.config import LabelConfig
    from pplkit.label.oracle_input import require_oracle
    from pplkit.label.scores import compute_scores
    from pplkit.label.segments import Segments
    from pplkit.storage.rollouts import read_rollouts

    config = LabelConfig(scores=tuple(names), gamma=gamma, seed=seed, value_samples=value_samples)
    require_oracle(config, oracle, "pass --oracle ZOO_DIR_OR_ZIP (the oracle of the rollouts' task), or --with LABELS.h5")
    segments = Segments(np.asarray(human.segment_episode, np.int32), np.asarray(human.segment_start, np.int32),
                        np.asarray(human.segment_step_index, np.int64), np.asarray(human.segment_policy, np.int32),
                        int(human.length))
    r = read_rollouts(rollouts, lazy=True)
    try:
        digest = str(human.provenance.get("rollouts", {}).get("content_sha256", ""))
        if digest and digest != str(r.attrs.get("content_sha256", "")):
            raise PplkitError(f"{rollouts} is not the rollouts file the human labels refer to (content checksum differs)",
                              "pass --rollouts with the file the answers were given on")
        uses = bool(config.critic_scores)
        results, _ = compute_scores(config.score_names, r, segments, model=oracle.model if uses else None,
                                    alpha=float(oracle.alpha) if uses else 0.0, config=config.critic_config(),
                                    monte_carlo=config.monte_carlo())
    finally:
        r.close()
    return {n: np.asarray(res.values, dtype=np.float64) for n, res in results.items()}


def agreement_report(human_path: Path | str, with_labels: Path | str | None = None, *, score_models: Sequence[str] = (),
                     oracle: Any = None, rollouts: Path | str | None = None, gamma: float = 0.99, seed: int = 0,
                     value_samples: int = 64) -> dict[str, Any]:
    """Agreement of each score model with the answers of the human-labels file ``human_path``.

    Scores come from ``with_labels`` (a labels file of the same rollouts; answers whose two
    segments it lacks, matched by (episode, start, length), are left out and counted as
    ``unmatched``), else from the human file itself (the scores it was written with).
    ``score_models`` not found there are computed on the human file's segments with the
    label stage's score code (:func:`score_segments` with ``gamma``, ``seed``, ``value_samples``;
    ``oracle`` for the critic models; ``rollouts`` defaults to the path in the file's
    provenance). Returns the JSON-ready report ``pplkit agree`` prints.
    """
    from pplkit.human.answers import answers_of_labels
    from pplkit.storage.labels import read_labels

    human_path = Path(human_path)
    human = read_labels(human_path)
    answers = answers_of_labels(human, human_path)
    if not answers:
        raise PplkitError(f"{human_path} holds no answers", "answer some pairs first (pplkit annotate)")
    source = read_labels(with_labels) if with_labels is not None else human
    source_name = str(with_labels) if with_labels is not None else f"{human_path} (its own scores)"
    if with_labels is not None:
        theirs = str(source.provenance.get("rollouts", {}).get("content_sha256", ""))
        ours = str(human.provenance.get("rollouts", {}).get("content_sha256", ""))
        if theirs and ours and theirs != ours:
            raise PplkitError(f"{with_labels} labels another rollouts file than {human_path}",
                              "pass --with the labels file made from the rollouts the answers are about")
    scores = {k: np.asarray(v, dtype=np.float64) for k, v in source.scores.items()}
    rows_of = _segment_index(source)
    wanted = list(dict.fromkeys(score_models))
    missing = [m for m in wanted if m not in scores]
    computed: list[str] = []
    if missing:
        if with_labels is not None:
            raise PplkitError(f"{with_labels} has no {', '.join(missing)} scores (it has {', '.join(sorted(scores))})",
                              "label it with those --score models, or leave out --with to compute them here")
        path = Path(rollouts) if rollouts is not None else Path(str(human.provenance.get("rollouts", {}).get("path", "")))
        scores.update(score_segments(human, missing, oracle, path, gamma=gamma, seed=seed, value_samples=value_samples))
        computed = list(missing)
    names = wanted or sorted(scores, key=lambda m: (MODEL_ORDER.index(m) if m in MODEL_ORDER else len(MODEL_ORDER), m))
    a_rows, b_rows, keep = [], [], []
    for x in answers:
        ka, kb = (x.a.episode, x.a.start, x.a.length), (x.b.episode, x.b.start, x.b.length)
        ra, rb = rows_of.get(ka, -1), rows_of.get(kb, -1)
        a_rows.append(ra)
        b_rows.append(rb)
        keep.append(ra >= 0 and rb >= 0 and x.choice in OUTCOME)
    a_idx, b_idx, keep_a = np.asarray(a_rows), np.asarray(b_rows), np.asarray(keep, dtype=bool)
    unmatched = int(sum(1 for ra, rb in zip(a_rows, b_rows) if ra < 0 or rb < 0))
    if not keep_a.any():
        raise PplkitError(f"no answer of {human_path} is about two segments of {source_name} with a preference",
                          "pass --with the labels file whose pairs were annotated")
    outcome = np.array([OUTCOME[x.choice] for x, k in zip(answers, keep) if k])
    delta = {m: scores[m][a_idx[keep_a]] - scores[m][b_idx[keep_a]] for m in names}
    choices = [x.choice for x in answers]
    return {
        "human": str(human_path), "scores_from": source_name, "computed": computed,
        "answers": len(answers), "used": int(keep_a.sum()), "unmatched": unmatched,
        "choices": {c: choices.count(c) for c in ("a", "b", "equal", "unsure")},
        "annotators": sorted({x.annotator for x in answers}),
        "models": agreement_table(delta, outcome),
        "inter_annotator": inter_annotator([x.pair_key for x in answers], [x.annotator for x in answers], choices),
    }


def _json_safe(x: Any) -> Any:
    if isinstance(x, float) and not math.isfinite(x):
        return None if math.isnan(x) else ("inf" if x > 0 else "-inf")
    if isinstance(x, dict):
        return {k: _json_safe(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_json_safe(v) for v in x]
    return x


def write_report(report: dict[str, Any], out: Path | str) -> list[Path]:
    """``agreement.json`` (NaN as null, ±∞ as "inf") and ``agreement.png`` in the folder ``out``."""
    from pplkit.storage.atomic import replace_via_temp

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    path = out / "agreement.json"
    with replace_via_temp(path) as tmp:
        tmp.write_text(json.dumps(_json_safe(report), indent=2, sort_keys=True))
    return [path, plot_agreement(report, out / "agreement.png")]


def plot_agreement(report: dict[str, Any], path: Path) -> Path:
    """Two panels over the score models: agreement with its 95% interval, and the fitted BT log-likelihood
    per answer above a coin flip's (ℓ/n − log ½, nats; 0 = the model explains nothing)."""
    from matplotlib.figure import Figure

    from pplkit.storage.atomic import replace_via_temp

    rows = report["models"]
    names = [r["model"] for r in rows]
    x = np.arange(len(rows))
    fig = Figure(figsize=(max(5.0, 1.4 * len(rows) + 2.5), 3.6), layout="constrained")
    ax1, ax2 = fig.subplots(1, 2)
    rate = np.array([r["agreement"]["rate"] for r in rows], dtype=np.float64)
    lo = np.array([r["agreement"]["ci95"][0] for r in rows], dtype=np.float64)
    hi = np.array([r["agreement"]["ci95"][1] for r in rows], dtype=np.float64)
    ax1.bar(x, np.nan_to_num(rate), color="tab:blue", alpha=0.8)
    ax1.errorbar(x, np.nan_to_num(rate), yerr=[np.nan_to_num(rate - lo), np.nan_to_num(hi - rate)], fmt="none",
                 ecolor="black", capsize=4)
    ax1.axhline(0.5, color="grey", lw=0.8, ls="--", label="chance")
    ax1.set_ylim(0, 1)
    ax1.set_xticks(x, names, rotation=20, fontsize=8)
    ax1.set_ylabel("agreement with people (95% Wilson)")
    ax1.legend(loc="lower right", fontsize=7)
    gain = np.array([r["bradley_terry"]["vs_coin"] / max(r["bradley_terry"]["n"], 1) for r in rows], dtype=np.float64)
    ax2.bar(x, np.nan_to_num(gain), color="tab:orange", alpha=0.8)
    ax2.set_xticks(x, names, rotation=20, fontsize=8)
    ax2.set_ylabel("BT fit: nats per answer over a coin flip")
    ax2.set_ylim(bottom=0)
    kappa = report["inter_annotator"]
    note = "" if kappa["method"] == "none" else f"; {kappa['method']} κ = {kappa['kappa']:.2f} on {kappa['shared_pairs']} pairs"
    fig.suptitle(f"score models vs {report['used']} human answers{note}", fontsize=10)
    with replace_via_temp(path) as tmp:
        fig.savefig(tmp, format="png", dpi=100)
    return path


__all__ = ["MODEL_ORDER", "OUTCOME", "agreement_report", "agreement_table", "bt_log_likelihood", "canonical",
           "cohen_kappa", "fit_temperature", "fleiss_kappa", "inter_annotator", "log_sigmoid", "model_agreement",
           "plot_agreement", "score_segments", "write_report"]
