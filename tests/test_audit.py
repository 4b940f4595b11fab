"""pplkit audit: Monte-Carlo ground truth from restored states, its statistics, and its refusals.

The ground truth is checked against an independent long Monte-Carlo (Gymnasium's own
``set_state`` and SB3's own ``predict``, no pplkit code on the way), and the telescoped
two-value form against per-step values on the recorded segments. HalfCheetah-v5 (MuJoCo,
no termination, cheap) carries the end-to-end tests; a discount of 0.9 keeps the horizon's
critic tail below 2e-3 of a value so that the references need none.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pandas as pd
import pytest
from typer.testing import CliRunner

from pplkit.audit import stats
from pplkit.audit.config import AuditConfig
from pplkit.cli.app import app
from pplkit.label.monte_carlo import ActorWeights, ValueJob, run_value_job
from tests.fixtures_zoo import make_zoo, run_cli

runner = CliRunner()
ENV = "HalfCheetah-v5"
GAMMA = 0.9


# --- statistics, against hand-computed values -------------------------------------------------

def test_wilson_interval_matches_the_formula_by_hand():
    # 8 of 10, z = 1.96: centre (0.8 + 0.19208) / 1.38416 = 0.71668, half 0.22667 (worked by hand)
    lo, hi = stats.wilson_interval(8, 10)
    assert lo == pytest.approx(0.4902, abs=1e-4) and hi == pytest.approx(0.9433, abs=1e-4)
    assert stats.wilson_interval(0, 5)[0] == 0.0 and stats.wilson_interval(5, 5)[1] == 1.0
    assert all(math.isnan(x) for x in stats.wilson_interval(0, 0))
    a = stats.agreement(np.array([True, True, False, True]))
    assert (a["n"], a["agree"], a["rate"]) == (4, 3, 0.75)


def test_spearman_error_trend_and_calibration_by_hand():
    assert stats.spearman(np.array([1, 2, 3, 4.0]), np.array([10, 20, 30, 40.0])) == pytest.approx(1.0)
    assert stats.spearman(np.array([1, 2, 3, 4.0]), np.array([4, 3, 2, 1.0])) == pytest.approx(-1.0)
    # ranks (1,2,3) vs (1,3,2): 1 − 6·2/(3·8) = 0.5
    assert stats.spearman(np.array([1, 2, 3.0]), np.array([1, 3, 2.0])) == pytest.approx(0.5)
    trend = stats.error_trend(np.array([1.0, 3.0, 5.0]), np.array([0, 100, 200]))
    assert trend["mean"] == pytest.approx(3.0) and trend["slope_per_100_steps"] == pytest.approx(2.0)
    d = np.array([0.1, 0.2, 0.3, 0.4, 1.0, 2.0, 3.0, 4.0])
    ok = np.array([False, True, False, True, True, True, True, True])
    curve = stats.calibration(d, ok, bins=2)
    assert [row["n"] for row in curve] == [4, 4] and [row["rate"] for row in curve] == [0.5, 1.0]
    np.testing.assert_array_equal(stats.calibrated_confidence(curve, np.array([0.05, 0.3, 2.5, 99.0])),
                                  [0.5, 0.5, 1.0, 1.0])


# --- the dataset the end-to-end tests share -----------------------------------------------------

@pytest.fixture(scope="module")
def cheetah(tmp_path_factory):
    """A HalfCheetah zoo, 2 × 2 recorded episodes of 30 steps and their labels (dense, 10 segments of 6)."""
    root = tmp_path_factory.mktemp("audit")
    make_zoo(root / "zoo", ENV, milestones=(0.2, 0.5), max_episode_steps=30)
    run_cli(["record", "--zoo", str(root / "zoo"), "--policy", "0.2,0.5", "--episodes", "2",
             "--num-envs", "2", "--out", str(root / "rollouts.h5")])
    run_cli(["label", str(root / "rollouts.h5"), "--oracle", str(root / "zoo"), "--score",
             "advantage,policy-regret,reward,advantage-td", "--segments", "10", "--segment-length", "6",
             "--pairing", "dense", "--gamma", str(GAMMA), "--value-samples", "16", "--out", str(root / "labels.h5")])
    return root


def _audit(root, out, *extra):
    return runner.invoke(app, ["audit", str(root / "labels.h5"), "--oracle", str(root / "zoo"), "--pairs", "12",
                               "--rollouts", "4", "--horizon", "60", "--envs", "4", "--out", str(out), *extra])


@pytest.fixture(scope="module")
def audited(cheetah):
    out = cheetah / "audit"
    result = _audit(cheetah, out)
    assert result.exit_code == 0, result.output
    return out, result.output


def test_audit_writes_its_report_tables_and_plots(audited):
    out, output = audited
    report = json.loads((out / "audit.json").read_text())
    assert report["pairs"]["audited"] == 12 and report["truth"]["rollouts"] == 4
    assert set(report["models"]) == {"advantage", "policy-regret", "reward", "advantage-td"}
    for entry in report["models"].values():
        a = entry["agreement"]["all"]
        assert a["n"] == 12 and 0 <= a["rate"] <= 1 and a["ci95"][0] <= a["rate"] <= a["ci95"][1]
    assert "own_truth" in report["models"]["policy-regret"] and "own_truth" in report["models"]["advantage"]
    label_score = report["pairs"]["label_score"]
    assert label_score == "advantage"  # the first --score
    assert "Monte-Carlo noise of V only" in report["models"][label_score]["stored_flip_probability"]["covers"]
    segments = pd.read_csv(out / "segments.csv")
    pairs = pd.read_csv(out / "pairs.csv")
    assert len(pairs) == 12 and set(pairs["a"]) | set(pairs["b"]) == set(segments["segment"])
    # the reward score's agreement is recomputed from the tables by hand
    s = segments.set_index("segment")
    d_reward = s.loc[pairs["a"], "score:reward"].to_numpy() - s.loc[pairs["b"], "score:reward"].to_numpy()
    d_truth = s.loc[pairs["a"], "truth"].to_numpy() - s.loc[pairs["b"], "truth"].to_numpy()
    np.testing.assert_allclose(d_truth, pairs["truth_delta"])
    assert report["models"]["reward"]["agreement"]["all"]["agree"] == int(np.sum(np.sign(d_reward) == np.sign(d_truth)))
    critic = report["critic"]["all"]
    assert critic["states"] == report["truth"]["states"] - report["truth"]["states_terminal"]
    assert critic["rmse"] >= abs(critic["mean_error"]) and set(report["critic"]) >= {"all", "sac-step1000-sr0.20"}
    assert {p.name for p in out.glob("audit_*.png")} == {f"audit_{m}.png" for m in report["models"]}
    assert "label audit: 12 pairs" in output and "wrote" in output
    assert not any(p.name.startswith(".") for p in out.iterdir())  # the journal is gone


def test_truth_is_the_segment_reward_plus_discounted_values(audited, cheetah):
    """G = Σ γ^k r_k + γ^L V(s_L) − V(s_0), with V read back from values.npz, by hand."""
    import h5py

    out, _ = audited
    segments = pd.read_csv(out / "segments.csv")
    values = np.load(out / "values.npz")
    v = dict(zip(values["keys"].tolist(), values["v_hard"].tolist()))
    with h5py.File(cheetah / "labels.h5") as f:
        step_index = f["segments/step_index"][:]
    with h5py.File(cheetah / "rollouts.h5") as f:
        rewards, timestep = f["steps/rewards"][:], f["steps/timestep"][:]
        episode, n_steps = f["steps/episode"][:], len(f["steps/rewards"])
    L = 6
    for _, row in segments.iterrows():
        t0 = int(step_index[int(row["segment"])])
        partial = sum(GAMMA ** k * float(rewards[t0 + k]) for k in range(L))
        last = t0 + L if timestep[t0] + L < 30 else n_steps + int(episode[t0])
        assert row["truth"] == pytest.approx(partial + GAMMA ** L * v[last] - v[t0], rel=1e-9, abs=1e-9)


def _independent_value(cheetah, row: int, rollouts: int, horizon: int, seed: int) -> tuple[float, float]:
    """V^π*(s_row) by a plain loop: Gymnasium's set_state(qpos, qvel), SB3's stochastic predict (torch RNG)."""
    import gymnasium as gym
    import h5py
    import torch

    from pplkit.oracle.zoo_models import load_oracle

    oracle = load_oracle(cheetah / "zoo")
    with h5py.File(cheetah / "rollouts.h5") as f:
        state = f["steps/sim_state"][row]
        spec = json.loads(f.attrs["sim_state"])
        seed_of = f["episodes/seed"][int(f["steps/episode"][row])]
    sizes = dict(zip(spec["components"], spec["sizes"]))
    nq, nv = sizes["QPOS"], sizes["QVEL"]
    qpos, qvel = state[1:1 + nq], state[1 + nq:1 + nq + nv]  # TIME (1 number) first, then QPOS, QVEL
    env = gym.make(ENV, max_episode_steps=None)
    torch.manual_seed(seed)
    returns = []
    for _ in range(rollouts):
        env.reset(seed=int(seed_of))
        env.unwrapped.set_state(qpos, qvel)
        obs = env.unwrapped._get_obs()
        g = 0.0
        for t in range(horizon):
            action, _ = oracle.model.predict(obs, deterministic=False)
            obs, reward, terminated, _, _ = env.step(action)
            g += GAMMA ** t * float(reward)
            if terminated:
                break
        returns.append(g)
    r = np.asarray(returns)
    return float(r.mean()), float(r.std(ddof=1) / math.sqrt(len(r)))


@pytest.mark.slow
def test_monte_carlo_values_agree_with_an_independent_long_monte_carlo(audited, cheetah):
    out, _ = audited
    values = np.load(out / "values.npz")
    keys, v, var = values["keys"], values["v_hard"], values["var_hard"]
    for i in [0, len(keys) // 2]:
        if keys[i] >= 120:  # a state after an episode's end has no stored row to restore independently
            continue
        ref, ref_se = _independent_value(cheetah, int(keys[i]), rollouts=48, horizon=100, seed=3)
        tail = GAMMA ** 60 * 50.0  # |V_critic| of an untrained critic is far below 50; γ^60 = 1.8e-3
        assert abs(v[i] - ref) < 4.5 * math.hypot(math.sqrt(var[i]), ref_se) + tail, (v[i], ref, var[i], ref_se)


def _job(oracle, r, rows, advance, keys, rollouts=6, horizon=60, seed=0):
    """A :class:`ValueJob` of rows of one episode, built by hand."""
    space = r.action_space
    after = np.minimum(rows + 1, r.n_steps - 1)
    return ValueJob(unit=0, env_json=r.env.to_json(), sim_state=dict(r.sim_state_spec),
                    episode_seed=int(r.episode_seed[int(r.episode[rows[0]])]), keys=np.asarray(keys, np.int64),
                    states=np.asarray(r.sim_state[rows]), observations=np.asarray(r.observations[rows]),
                    timesteps=np.asarray(r.timestep[rows], np.int64), advance=np.asarray(advance, bool),
                    actions=np.asarray(r.actions[rows]), expected=np.asarray(r.observations[after]),
                    rollouts=rollouts, horizon=horizon, gamma=GAMMA, alpha=oracle.alpha, seed=seed, envs=4,
                    actor=ActorWeights.from_model(oracle.model), action_low=np.asarray(space.low, np.float32),
                    action_high=np.asarray(space.high, np.float32))


@pytest.mark.slow
def test_telescoped_truth_equals_per_step_monte_carlo_and_restores_are_exact(cheetah):
    """Σ_k γ^k [Q̂(s_k, a_k) − V̂(s_k)] with Q̂ from restoring s_k and stepping a_k (fresh noise per step)
    equals the two-value form within its Monte-Carlo error: the dynamics are deterministic given the state."""
    from pplkit.oracle.zoo_models import load_oracle
    from pplkit.storage.rollouts import read_rollouts

    oracle = load_oracle(cheetah / "zoo")
    r = read_rollouts(cheetah / "rollouts.h5")
    t0, L = 3, 4  # rows 3..6 of episode 0 (30 steps)
    rows = np.arange(t0, t0 + L + 1)
    v = run_value_job(_job(oracle, r, rows, np.zeros(L + 1, bool), rows))
    q = run_value_job(_job(oracle, r, rows[:L], np.ones(L, bool), 10_000 + rows[:L]))  # other noise keys: independent
    np.testing.assert_array_equal(q["restore_error"], 0.0)  # stepping a restored s_k reproduces s_k+1 bit for bit
    def est(res):  # the critic's tail (γ^60 = 1.8e-3 of a value) is left out on both sides
        return res["hard"].mean(axis=1)

    def var(res):
        return res["hard"].var(axis=1, ddof=1) / res["hard"].shape[1]

    rewards = np.asarray(r.rewards[rows[:L]], np.float64)
    disc = GAMMA ** np.arange(L)
    telescoped = float(np.sum(disc * rewards) + GAMMA ** L * est(v)[L] - est(v)[0])
    per_step = float(np.sum(disc * (rewards + GAMMA * est(q) - est(v)[:L])))
    se = math.sqrt(var(v)[0] + GAMMA ** (2 * L) * var(v)[L] + np.sum(disc ** 2 * (GAMMA ** 2 * var(q) + var(v)[:L])))
    assert abs(telescoped - per_step) < 4.5 * se + 1e-9, (telescoped, per_step, se)


@pytest.mark.slow
def test_same_seed_same_numbers_whatever_the_envs_and_processes(cheetah, audited, tmp_path):
    out, _ = audited
    result = _audit(cheetah, tmp_path / "again", "--envs", "3", "--processes", "2")
    assert result.exit_code == 0, result.output
    a = np.load(out / "values.npz")
    b = np.load(tmp_path / "again" / "values.npz")
    np.testing.assert_array_equal(a["keys"], b["keys"])
    np.testing.assert_allclose(a["v_hard"], b["v_hard"], rtol=1e-6)  # the critic's tail: float32 batching
    result = _audit(cheetah, tmp_path / "other-seed", "--seed", "1")
    assert result.exit_code == 0
    assert not np.allclose(np.load(tmp_path / "other-seed" / "values.npz")["v_hard"][:3], a["v_hard"][:3])


def test_reuse_takes_an_earlier_audits_values_and_rolls_out_nothing(cheetah, audited, tmp_path):
    out, _ = audited
    result = _audit(cheetah, tmp_path / "reused", "--reuse", str(out))
    assert result.exit_code == 0, result.output
    assert ": 0 env steps" in result.output.replace(",", "")
    np.testing.assert_array_equal(pd.read_csv(out / "segments.csv")["truth"],
                                  pd.read_csv(tmp_path / "reused" / "segments.csv")["truth"])
    result = _audit(cheetah, tmp_path / "mismatch", "--reuse", str(out), "--horizon", "50")
    assert result.exit_code == 2 and "horizon" in result.output


def test_an_interrupted_audit_resumes_from_its_journal(cheetah, audited, tmp_path):
    from pplkit.audit import audit_labels
    from pplkit.oracle.zoo_models import load_oracle

    oracle = load_oracle(cheetah / "zoo")
    config = AuditConfig(pairs=12, rollouts=4, horizon=60, envs=4)
    calls = []

    def stop_after_one_unit(done: int, total: int) -> None:
        calls.append(done)
        if len(calls) == 2:  # the first call is before any unit; the second after the first unit
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        audit_labels(cheetah / "labels.h5", oracle, tmp_path / "a", config, progress=stop_after_one_unit)
    assert not (tmp_path / "a" / "audit.json").exists()
    from pplkit.errors import PplkitError

    with pytest.raises(PplkitError, match="--resume"):
        audit_labels(cheetah / "labels.h5", oracle, tmp_path / "a", config)
    import dataclasses

    result = audit_labels(cheetah / "labels.h5", oracle, tmp_path / "a", dataclasses.replace(config, resume=True))
    assert 0 < result.units_run < result.units_total
    out, _ = audited
    np.testing.assert_array_equal(np.load(out / "values.npz")["v_hard"], np.load(tmp_path / "a" / "values.npz")["v_hard"])


# --- refusals: one error line, exit 2, nothing written ------------------------------------------

def _refused(result, fragment):
    assert result.exit_code == 2, result.output
    lines = [line for line in result.output.splitlines() if line.strip()]
    assert lines[0].startswith("error:") and fragment in result.output, result.output
    assert "Traceback" not in result.output


@pytest.mark.parametrize("argv, fragment", [
    (["--pairs", "0"], "--pairs"),
    (["--rollouts", "1"], "--rollouts"),
    (["--horizon", "0"], "--horizon"),
    (["--pairs", "100000", "--rollouts", "10000", "--horizon", "100000"], "env steps"),
    (["--pairs", "9999"], "not ties"),
])
def test_bad_numbers_are_refused(cheetah, tmp_path, argv, fragment):
    result = runner.invoke(app, ["audit", str(cheetah / "labels.h5"), "--oracle", str(cheetah / "zoo"),
                                 "--out", str(tmp_path / "x"), *argv])
    _refused(result, fragment)
    assert not (tmp_path / "x" / "audit.json").exists()


def test_outputs_onto_or_inside_inputs_are_refused(cheetah, tmp_path):
    _refused(_audit(cheetah, cheetah / "labels.h5"), "labels")
    _refused(_audit(cheetah, cheetah / "zoo" / "audit"), "inside")
    assert not (cheetah / "zoo" / "audit").exists()


def test_rollouts_without_states_and_oracles_of_another_task_are_refused(cheetah, tmp_path):
    make_zoo(tmp_path / "pendulum-zoo", "Pendulum-v1", milestones=(0.2,))
    _refused(_audit(cheetah, tmp_path / "o", "--oracle", str(tmp_path / "pendulum-zoo")), "HalfCheetah-v5")
    run_cli(["record", "--zoo", str(cheetah / "zoo"), "--policy", "0.2", "--episodes", "1", "--no-sim-state",
             "--out", str(tmp_path / "r.h5")])
    run_cli(["label", str(tmp_path / "r.h5"), "--score", "reward", "--segments", "4", "--segment-length", "6",
             "--out", str(tmp_path / "l.h5")])
    result = runner.invoke(app, ["audit", str(tmp_path / "l.h5"), "--oracle", str(cheetah / "zoo"), "--pairs", "2",
                                 "--out", str(tmp_path / "o2")])
    _refused(result, "--no-sim-state")


@pytest.mark.slow
def test_the_audit_on_a_local_ray_instance_gives_the_local_values(cheetah, audited, tmp_path):
    pytest.importorskip("ray")
    from pplkit.build.ray_executor import local_only_environment

    local_only_environment()
    result = _audit(cheetah, tmp_path / "ray", "--ray", "local")
    assert result.exit_code == 0, result.output
    out, _ = audited
    np.testing.assert_array_equal(np.load(out / "values.npz")["keys"], np.load(tmp_path / "ray" / "values.npz")["keys"])
    np.testing.assert_allclose(np.load(out / "values.npz")["v_hard"], np.load(tmp_path / "ray" / "values.npz")["v_hard"],
                               rtol=1e-6)
