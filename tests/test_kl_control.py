"""policy-regret's KL under control (issue #27): score parts, the KL's log-std floor, KL share, plots."""

from __future__ import annotations

import dataclasses
import math

import h5py
import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from pplkit.actions import ActionScaler
from pplkit.errors import PplkitError
from pplkit.label import LabelConfig, ModelOracle, label_rollouts
from pplkit.label.analysis import axis_label, kl_share, plot_labels, score_axis
from pplkit.label.critic import CriticConfig, evaluate_kl, evaluate_kl_pair, evaluate_values
from pplkit.label.critic_pass import estimate_steps
from pplkit.label.kl_bound import DEFAULT_KL_LOG_STD_MIN, labels_differ, parse_kl_log_std_min, summary_line
from pplkit.label.scores import POLICY_REGRET_PARTS, compute_scores
from pplkit.label.segments import Segments, sample_segments
from pplkit.options import options_from_mapping
from pplkit.storage.labels import check_labels, read_labels, write_labels
from pplkit.storage.rollouts import write_rollouts
from pplkit.storage.validate import validate_file
from tests.fixtures_rollouts import default_policies, synthetic_rollouts, tiny_sac

torch.set_num_threads(1)
ALPHA = 0.2
GAMMA = 0.9
runner = CliRunner()


@pytest.fixture(scope="module")
def model():
    return tiny_sac(seed=3, alpha=ALPHA)


def mixed():
    """sac, gaussian-noise and random episodes, truncated but the last (terminated)."""
    return synthetic_rollouts(lengths=(14, 11, 9, 12, 8), episode_policy=(0, 1, 2, 0, 0), policies=default_policies()[:3], seed=7)


def segments(r, k=10, length=4, seed=0):
    return sample_segments(r.episode_offset, r.episode_length, r.episode_policy, r.policy_ids(), k, length,
                           np.random.default_rng(seed))


def oracle_log_std(model, r):
    with torch.inference_mode():
        _, ls, _ = model.actor.get_action_dist_params(torch.from_numpy(np.asarray(r.observations, np.float32)))
    return ls.numpy()


def a_binding_floor(model, r):
    """A floor that some log-std (π*'s or a sac β's) lies below, and some above."""
    ls = np.concatenate([oracle_log_std(model, r).ravel(), r.dist_log_std[np.isfinite(r.dist_log_std)].ravel()])
    return float(np.quantile(ls, 0.3))


# ---------------------------------------------------------------- the parts


def test_parts_add_up_to_the_score_and_match_the_per_step_quantities_by_hand(model):
    r = mixed()
    seg = segments(r)
    config = CriticConfig(gamma=GAMMA, value_samples=8, seed=2, batch_size=60)
    scores, _ = compute_scores(["policy-regret", "advantage"], r, seg, model=model, alpha=ALPHA, config=config)
    pr = scores["policy-regret"]
    assert set(pr.parts) == set(POLICY_REGRET_PARTS)
    total = sum(pr.parts[n] for n in POLICY_REGRET_PARTS)
    np.testing.assert_allclose(total, pr.values, rtol=1e-12, atol=1e-12)
    # the advantage part is the advantage score itself (the same terms, the same sums)
    np.testing.assert_array_equal(pr.parts["advantage"], scores["advantage"].values)
    assert scores["advantage"].parts is None

    # one segment by hand from the per-step passes over every step
    T = r.n_steps
    unit = ActionScaler(r.action_space).scale(r.actions)
    q, v, _, v_soft, _ = evaluate_values(model, ALPHA, r.observations, unit, np.arange(T), config)
    kl = evaluate_kl(model, r, np.arange(T), config)
    k = int(np.argmax(seg.episode == 0))  # a segment of a truncated episode: a tail
    e = int(seg.episode[k])
    o, n = int(r.episode_offset[e]), int(r.episode_length[e])
    end = o + n
    W = min(round(1 / (1 - GAMMA)), n)
    C = max(0.0, float(np.mean(kl[end - W:end]))) / (1 - GAMMA)
    adv = ent = kl_rec = kl_tail = 0.0
    for j in range(seg.length):
        t = int(seg.step_index[k]) + j
        H = (v_soft[t] - v[t]) / ALPHA  # Ĥ(s) = −(1/N) Σ log π*(a_i|s): α Ĥ = V_soft − V
        K_rec = sum(GAMMA**lag * kl[t + lag] for lag in range(1, end - t))
        adv += GAMMA**j * (q[t] - v[t])
        ent += GAMMA**j * (-ALPHA * H)
        kl_rec += GAMMA**j * (-ALPHA * K_rec)
        kl_tail += GAMMA**j * (-ALPHA * GAMMA ** (end - t) * C)
    got = {n_: float(pr.parts[n_][k]) for n_ in POLICY_REGRET_PARTS}
    # (critic batches of other shapes: float32 rounding)
    assert got["advantage"] == pytest.approx(adv, abs=1e-5)
    assert got["entropy"] == pytest.approx(ent, abs=1e-5)
    assert got["kl"] == pytest.approx(kl_rec, rel=1e-9, abs=1e-9)
    assert got["kl_tail"] == pytest.approx(kl_tail, rel=1e-9, abs=1e-12) and kl_tail < 0
    # a segment of the terminated (last) episode has no tail
    last = seg.episode == len(r.episode_length) - 1
    if last.any():
        assert np.all(pr.parts["kl_tail"][last] == 0)


def test_labels_file_stores_the_parts_and_validate_checks_they_add_up(model, tmp_path):
    r = mixed()
    write_rollouts(tmp_path / "r.h5", r)
    config = LabelConfig(scores=("advantage", "policy-regret"), segments=12, segment_length=4, value_samples=4, seed=1)
    out = tmp_path / "l.h5"
    labels = label_rollouts(config, tmp_path / "r.h5", ModelOracle(model), out)
    assert validate_file(out).ok, validate_file(out).problems
    back = read_labels(out)
    assert sorted(back.score_parts) == [f"policy-regret.{p}" for p in sorted(POLICY_REGRET_PARTS)]
    with h5py.File(out, "r") as f:
        for name, values in labels.score_parts.items():
            assert f[f"score_parts/{name}"].dtype == np.float64 and f[f"score_parts/{name}"].shape == (12,)
            np.testing.assert_array_equal(f[f"score_parts/{name}"][()], values)
    assert labels.provenance["scores"]["score_parts"] == sorted(labels.score_parts)
    # parts that do not add up are refused by the writer and named by the checker
    bad = dataclasses.replace(back, score_parts={**back.score_parts,
                                                 "policy-regret.kl": back.score_parts["policy-regret.kl"] + 1.0})
    assert any("do not add up to scores/policy-regret" in p for p in check_labels(bad))
    with pytest.raises(ValueError, match="do not add up"):
        write_labels(tmp_path / "bad.h5", bad)
    orphan = dataclasses.replace(back, score_parts={"reward.x": np.zeros(12)})
    assert any("there is no scores/reward array" in p for p in check_labels(orphan))


# ---------------------------------------------------------------- the floor


def test_the_floor_changes_the_kl_and_policy_regret_and_nothing_else(model):
    r = mixed()
    seg = segments(r, k=14)
    floor = a_binding_floor(model, r)
    names = ["reward", "advantage", "advantage-td", "policy-regret"]
    free_cfg = CriticConfig(gamma=GAMMA, value_samples=6, seed=4)
    floor_cfg = dataclasses.replace(free_cfg, kl_log_std_min=floor)
    free, _ = compute_scores(names, r, seg, model=model, alpha=ALPHA, config=free_cfg)
    floored, stats = compute_scores(names, r, seg, model=model, alpha=ALPHA, config=floor_cfg)
    for name in ("reward", "advantage", "advantage-td"):
        np.testing.assert_array_equal(floored[name].values, free[name].values)
    for part in ("advantage", "entropy"):
        np.testing.assert_array_equal(floored["policy-regret"].parts[part], free["policy-regret"].parts[part])
    assert not np.array_equal(floored["policy-regret"].parts["kl"], free["policy-regret"].parts["kl"])
    assert not np.array_equal(floored["policy-regret"].values, free["policy-regret"].values)
    np.testing.assert_array_equal(floored["policy-regret"].stderr, free["policy-regret"].stderr)  # V_soft's noise only
    # the same pass also gave the unfloored score: exactly the run without a floor
    np.testing.assert_array_equal(floored["policy-regret"].unbounded.values, free["policy-regret"].values)
    assert free["policy-regret"].unbounded is None and stats.kl_clamped_states > 0
    # Q, V, V_soft untouched; the KL only where a log-std lies below the floor
    T = r.n_steps
    mask = np.ones(T, bool)
    a = estimate_steps(model, ALPHA, r, mask, mask, free_cfg)
    b = estimate_steps(model, ALPHA, r, mask, mask, floor_cfg)
    for field in ("q", "v", "v_var", "v_soft", "v_soft_var"):
        np.testing.assert_array_equal(getattr(a, field), getattr(b, field))
    np.testing.assert_array_equal(b.kl_unbounded, a.kl)
    ls = oracle_log_std(model, r)
    below = (ls < np.float32(floor)).any(axis=1)
    sac = r.policy == 0
    below[sac] |= (r.dist_log_std[sac] < np.float32(floor)).any(axis=1)
    np.testing.assert_array_equal(b.kl_clamped, below)
    np.testing.assert_array_equal(b.kl[~below], a.kl[~below])
    assert np.all(b.kl[below] != a.kl[below])


def test_the_sac_kl_with_the_floor_is_the_closed_form_of_the_floored_gaussians(model):
    from pplkit.distributions import gaussian_kl

    r = synthetic_rollouts(lengths=(20,), seed=3)
    floor = a_binding_floor(model, r)
    got = evaluate_kl(model, r, np.arange(20), CriticConfig(kl_log_std_min=floor))
    with torch.inference_mode():
        mean, ls, _ = model.actor.get_action_dist_params(torch.from_numpy(r.observations))
    b = np.float32(floor)
    want = gaussian_kl(r.dist_mean, np.maximum(r.dist_log_std, b), mean.numpy(), np.maximum(ls.numpy(), b))
    np.testing.assert_allclose(got, want, rtol=1e-12)


def test_a_floor_no_step_reaches_is_bit_identical_to_none(model, tmp_path):
    r = mixed()
    write_rollouts(tmp_path / "r.h5", r)
    lowest = min(float(oracle_log_std(model, r).min()), float(np.nanmin(r.dist_log_std)))
    base = LabelConfig(scores=("policy-regret", "advantage"), segments=12, segment_length=4, value_samples=4,
                       label="bradley-terry", bt_flip_rate=0.2, kl_log_std_min=None)
    runs = {}
    for name, floor in (("none", None), ("sb3", -20.0), ("below", math.floor(lowest) - 1.0)):
        runs[name] = label_rollouts(dataclasses.replace(base, kl_log_std_min=floor), tmp_path / "r.h5", ModelOracle(model),
                                    tmp_path / f"{name}.h5")
    shas = {n: lb.attrs["content_sha256"] for n, lb in runs.items()}
    assert len(set(shas.values())) == 1, shas  # every array, bit for bit
    report = runs["sb3"].provenance["scores"]["kl_log_std_min"]
    assert report["min"] == -20.0 and report["clamped_steps"] == 0 and report["labels_changed"] == 0
    assert report["segments_changed"] == 0 and report["pairs_reordered"] == 0


def test_the_label_change_count_is_the_count_of_two_labellings(model, tmp_path):
    r = mixed()
    write_rollouts(tmp_path / "r.h5", r)
    floor = a_binding_floor(model, r)
    plain = LabelConfig(scores=("policy-regret",), segments=30, segment_length=4, value_samples=4, seed=5, kl_log_std_min=None)
    median = float(np.median(label_rollouts(plain, tmp_path / "r.h5", ModelOracle(model), tmp_path / "m.h5")
                             .scores["policy-regret"]))
    for extra in ({}, {"label": "bradley-terry", "bt_flip_rate": 0.1}, {"skip_threshold": median, "tie_threshold": 0.01},
                  {"myopic_gamma": 0.7, "mistake_rate": 0.2}):
        base = LabelConfig(scores=("policy-regret",), segments=30, segment_length=4, value_samples=4, seed=5,
                           pairing="dense", **extra)
        free = label_rollouts(dataclasses.replace(base, kl_log_std_min=None), tmp_path / "r.h5", ModelOracle(model),
                              tmp_path / "free.h5")
        floored = label_rollouts(dataclasses.replace(base, kl_log_std_min=floor), tmp_path / "r.h5", ModelOracle(model),
                                 tmp_path / "floored.h5")
        report = floored.provenance["scores"]["kl_log_std_min"]
        # by hand: the same candidate pairs (same segments and pairing); a pair counts where one
        # labelling keeps it and the other skips it, or both keep it with different labels
        key = lambda lb: {(int(a), int(b)): float(y) for a, b, y in zip(lb.pair_a, lb.pair_b, lb.label)}  # noqa: E731
        kf, kb = key(free), key(floored)
        by_hand = len(set(kf) ^ set(kb)) + sum(kf[p] != kb[p] for p in set(kf) & set(kb))
        assert report["labels_changed"] == by_hand, extra
        assert report["candidate_pairs"] == 30 * 29 // 2 and report["labels"] == floored.n_pairs
        assert report["segments_changed"] == int(np.count_nonzero(floored.scores["policy-regret"] != free.scores["policy-regret"]))
        assert report["clamped_steps"] > 0
        s, f = floored.scores["policy-regret"], free.scores["policy-regret"]
        assert report["pairs_reordered"] <= report["candidate_pairs"]
        if not extra:
            assert by_hand == report["pairs_reordered"] and by_hand > 0  # deterministic labels: the sign is the label
            assert np.any(np.sign(s[floored.pair_a] - s[floored.pair_b]) != np.sign(f[floored.pair_a] - f[floored.pair_b]))


def test_labels_differ_counts_kept_skipped_and_relabelled_pairs():
    from pplkit.label.preferences import PairLabels

    def pl(keep, label):
        keep = np.asarray(keep, bool)
        return PairLabels(keep, np.zeros(keep.sum()), np.asarray(label, np.float32), np.zeros(keep.sum(), bool),
                          np.zeros(keep.sum(), bool))

    assert labels_differ(pl([1, 1, 1, 0], [1, 0, 0.5]), pl([1, 1, 0, 1], [1, 1, 0])) == 3  # relabelled, skipped, kept
    assert labels_differ(pl([1, 1], [1, 0]), pl([1, 1], [1, 0])) == 0


def test_provenance_records_the_floor_and_the_default_is_cpls(model, tmp_path):
    r = mixed()
    write_rollouts(tmp_path / "r.h5", r)
    assert LabelConfig().kl_log_std_min == DEFAULT_KL_LOG_STD_MIN == -5.0
    config = LabelConfig(scores=("policy-regret",), segments=8, segment_length=4, value_samples=4)
    labels = label_rollouts(config, tmp_path / "r.h5", ModelOracle(model), tmp_path / "l.h5")
    prov = read_labels(tmp_path / "l.h5").provenance
    assert prov["config"]["kl_log_std_min"] == -5.0
    entry = prov["scores"]["kl_log_std_min"]
    assert entry["min"] == -5.0 and entry["used"] is True and "never Q, V" in entry["applies_to"]
    assert entry == labels.provenance["scores"]["kl_log_std_min"]
    assert {"kl_steps", "clamped_steps", "segments_changed", "pairs_reordered", "labels_changed"} <= set(entry)
    with h5py.File(tmp_path / "l.h5", "r") as f:
        assert f.attrs["label_definitions"] == 3
    off = label_rollouts(dataclasses.replace(config, kl_log_std_min=None), tmp_path / "r.h5", ModelOracle(model),
                         tmp_path / "off.h5")
    assert off.provenance["scores"]["kl_log_std_min"]["min"] is None
    assert "clamped_steps" not in off.provenance["scores"]["kl_log_std_min"]
    adv = label_rollouts(dataclasses.replace(config, scores=("advantage",)), tmp_path / "r.h5", ModelOracle(model),
                         tmp_path / "adv.h5")
    assert adv.provenance["scores"]["kl_log_std_min"]["used"] is False and adv.score_parts == {}
    assert summary_line(adv.provenance["scores"]["kl_log_std_min"]) is None
    assert summary_line(entry).startswith("-5: ")


def test_the_floor_option_from_a_recipe_and_its_errors():
    assert options_from_mapping(LabelConfig, {"kl_log_std_min": "none"}) == {"kl_log_std_min": None}
    assert options_from_mapping(LabelConfig, {"kl-log-std-min": -3}) == {"kl_log_std_min": -3.0}
    assert options_from_mapping(LabelConfig, {"kl_log_std_min": "-4.5"}, flags=True) == {"kl_log_std_min": -4.5}
    assert parse_kl_log_std_min("OFF") is None
    with pytest.raises(PplkitError, match=r"must be in \[-20, 2\], got 3"):
        options_from_mapping(LabelConfig, {"kl_log_std_min": 3}, "[label] of r.toml")
    with pytest.raises(PplkitError, match="'lots' is not a number or none"):
        options_from_mapping(LabelConfig, {"kl_log_std_min": "lots"}, "[label] of r.toml")
    with pytest.raises(PplkitError, match=r"kl-log-std-min must be in \[-20, 2\], got -30"):
        LabelConfig(kl_log_std_min=-30.0)
    with pytest.raises(PplkitError, match="kl-log-std-min must be a finite number, got nan"):
        CriticConfig(kl_log_std_min=float("nan"))


@pytest.mark.parametrize("value, fragment", [("lots", "'lots' is not a number or none"),
                                             ("3", "--kl-log-std-min must be in [-20, 2], got 3"),
                                             ("-21", "must be in [-20, 2], got -21")])
def test_cli_refuses_a_bad_floor_with_one_error_line(tmp_path, value, fragment):
    from pplkit.cli.app import app

    write_rollouts(tmp_path / "r.h5", mixed())
    out = tmp_path / "l.h5"
    result = runner.invoke(app, ["label", str(tmp_path / "r.h5"), "--score", "reward", "--segments", "4",
                                 "--segment-length", "4", "--kl-log-std-min", value, "--out", str(out)])
    assert result.exit_code == 2, result.output
    lines = [line for line in result.output.splitlines() if line.startswith("error:")]
    assert len(lines) == 1 and fragment in lines[0], result.output
    assert "Traceback" not in result.output and not out.exists()


@pytest.mark.slow
def test_cli_label_prints_the_kl_share_and_the_floor_within_80_columns(model, tmp_path):
    from pplkit.cli.app import app

    write_rollouts(tmp_path / "r.h5", mixed())
    model.save(tmp_path / "oracle.zip")
    out = tmp_path / "l.h5"
    result = runner.invoke(app, ["label", str(tmp_path / "r.h5"), "--oracle", str(tmp_path / "oracle.zip"),
                                 "--score", "policy-regret,advantage", "--segments", "12", "--segment-length", "4",
                                 "--value-samples", "4", "--kl-log-std-min", "-0.5", "--out", str(out)],
                           env={"COLUMNS": "80"})
    assert result.exit_code == 0, result.output
    assert "policy-regret parts per behaviour policy" in result.output and "KL %" in result.output
    assert "KL log-std floor" in result.output and "-0.5: " in result.output and "labels differ" in result.output
    assert max(len(line) for line in result.output.splitlines()) <= 80
    info = runner.invoke(app, ["info", str(out)], env={"COLUMNS": "80"})
    assert info.exit_code == 0, info.output
    assert "KL %" in info.output and "KL log-std floor of policy-regret: -0.5" in info.output
    assert max(len(line) for line in info.output.splitlines()) <= 80
    none = runner.invoke(app, ["label", str(tmp_path / "r.h5"), "--oracle", str(tmp_path / "oracle.zip"),
                               "--score", "policy-regret", "--segments", "12", "--segment-length", "4",
                               "--value-samples", "4", "--kl-log-std-min", "none", "--out", str(tmp_path / "n.h5")])
    assert none.exit_code == 0, none.output
    assert read_labels(tmp_path / "n.h5").provenance["scores"]["kl_log_std_min"]["min"] is None


# ---------------------------------------------------------------- KL share and plots


def test_kl_share_by_hand(model, tmp_path):
    r = mixed()
    write_rollouts(tmp_path / "r.h5", r)
    labels = label_rollouts(LabelConfig(scores=("policy-regret",), segments=16, segment_length=4, value_samples=4),
                            tmp_path / "r.h5", ModelOracle(model), tmp_path / "l.h5")
    share = kl_share(labels)
    p = {n: labels.score_parts[f"policy-regret.{n}"] for n in POLICY_REGRET_PARTS}
    for row, pol in enumerate(labels.policies):
        sel = labels.segment_policy == row
        if not sel.any():
            assert pol.id not in share
            continue
        kl = np.abs(p["kl"][sel] + p["kl_tail"][sel])
        want = np.mean(kl / (np.abs(p["advantage"][sel]) + np.abs(p["entropy"][sel]) + kl))
        assert share[pol.id]["kl_share"] == pytest.approx(want, rel=1e-12)
        assert share[pol.id]["kl"] == pytest.approx(float(p["kl"][sel].mean()))
        assert share[pol.id]["segments"] == int(sel.sum())
    assert kl_share(dataclasses.replace(labels, score_parts={})) is None


def test_heavy_tailed_scores_get_a_symlog_axis_and_the_label_says_so(model, tmp_path, monkeypatch):
    import pplkit.label.analysis as analysis

    rng = np.random.default_rng(0)
    normal = rng.normal(size=3000)
    assert score_axis(normal) == {"scale": "linear"}
    assert axis_label("advantage", score_axis(normal)) == "advantage score"
    heavy = np.concatenate([rng.normal(0.3, 0.4, 1000), -np.exp(rng.uniform(5, 16, 2000))])  # the demo's shape
    axis = score_axis(heavy, [heavy[:1000], heavy[1000:]])
    assert axis["scale"] == "symlog" and axis["tail_ratio"] > 20
    assert axis["linthresh"] == pytest.approx(np.subtract(*np.quantile(heavy[:1000], (0.75, 0.25))))
    assert "symlog axis" in axis_label("policy-regret", axis)

    r = mixed()
    write_rollouts(tmp_path / "r.h5", r)
    labels = label_rollouts(LabelConfig(scores=("policy-regret", "advantage"), segments=16, segment_length=4,
                                        value_samples=4), tmp_path / "r.h5", ModelOracle(model),
                            tmp_path / "l.h5")
    n = labels.n_segments
    labels.scores["policy-regret"] = np.where(np.arange(n) % 2 == 0, rng.normal(0, 1, n), -np.exp(rng.uniform(5, 15, n)))
    labels.scores["advantage"] = rng.normal(size=n)
    figures = {}

    def keep(fig, path):
        figures[path.name] = fig
        return path

    monkeypatch.setattr(analysis, "_save", keep)
    plot_labels(labels, tmp_path / "plots")
    heavy_axes = [ax for ax in figures["scores_policy-regret.png"].axes if ax.get_xlabel()]
    plain_axes = [ax for ax in figures["scores_advantage.png"].axes if ax.get_xlabel()]
    assert heavy_axes and all(ax.get_xscale() == "symlog" and "symlog axis" in ax.get_xlabel() for ax in heavy_axes)
    assert plain_axes and all(ax.get_xscale() == "linear" and ax.get_xlabel() == "advantage score" for ax in plain_axes)


def test_the_kl_pair_has_three_rows_and_no_floor_means_equal_rows(model):
    r = mixed()
    out = evaluate_kl_pair(model, r, np.arange(r.n_steps), CriticConfig(seed=1))
    assert out.shape == (3, r.n_steps)
    np.testing.assert_array_equal(out[0], out[1])
    assert not out[2].any()


def test_only_policy_regret_has_parts(model):
    # the other score models are not split, and have no unfloored twin
    r = mixed()
    seg = Segments(episode=np.array([0], np.int32), start=np.array([0], np.int32), step_index=np.array([0]),
                   policy=np.array([0], np.int32), length=3)
    scores, _ = compute_scores(["reward", "advantage-td"], r, seg, model=model, alpha=ALPHA, config=CriticConfig())
    assert scores["reward"].parts is None and scores["advantage-td"].unbounded is None
