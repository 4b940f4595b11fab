"""``--score mc-advantage``: the Monte-Carlo advantage sum as a label score, against hand and audit values.

S(σ) = Σ_{k<L} γ^k r_k + γ^L V̂(s_L) − V̂(s_0), V̂ from K oracle rollouts of H steps from the
restored states (:mod:`pplkit.label.monte_carlo`). Checked here: a hand recomputation from
the rollouts' raw returns with the critic's bootstrap evaluated by SB3's own critic; equality
with ``pplkit audit``'s ground truth G for the same segments, K, H and seed; the seed's
stream; the standard error and the flip probability's shared-state covariance (by hand);
provenance; and the refusals. HalfCheetah-v5 (MuJoCo, no termination, cheap) at γ = 0.9.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pandas as pd
import pytest
from typer.testing import CliRunner

from pplkit.cli.app import app
from pplkit.executor import LocalExecutor
from pplkit.label.critic import CriticConfig
from pplkit.label.monte_carlo import ActorWeights, MonteCarloConfig, ValueJob, run_value_job
from pplkit.label.scores import StateValueScores, compute_scores
from pplkit.label.segments import Segments
from tests.fixtures_zoo import make_zoo, run_cli

runner = CliRunner()
ENV = "HalfCheetah-v5"
GAMMA = 0.9
K, H, N, L = 4, 60, 16, 6
EPISODE = 30  # steps per recorded episode


@pytest.fixture(scope="module")
def cheetah(tmp_path_factory):
    """A HalfCheetah zoo, 2 × 2 recorded episodes of 30 steps, and labels with mc-advantage (dense, 12 segments of 6)."""
    root = tmp_path_factory.mktemp("mc")
    make_zoo(root / "zoo", ENV, milestones=(0.2, 0.5), max_episode_steps=EPISODE)
    run_cli(["record", "--zoo", str(root / "zoo"), "--policy", "0.2,0.5", "--episodes", "2",
             "--num-envs", "2", "--out", str(root / "rollouts.h5")])
    run_cli(["label", str(root / "rollouts.h5"), "--oracle", str(root / "zoo"), "--score", "mc-advantage,advantage,reward",
             "--segments", "12", "--segment-length", str(L), "--pairing", "dense", "--gamma", str(GAMMA),
             "--value-samples", str(N), "--mc-rollouts", str(K), "--mc-horizon", str(H), "--out", str(root / "labels.h5")])
    return root


@pytest.fixture(scope="module")
def loaded(cheetah):
    from pplkit.oracle.zoo_models import load_oracle
    from pplkit.storage.rollouts import read_rollouts

    return load_oracle(cheetah / "zoo"), read_rollouts(cheetah / "rollouts.h5")


def _segments(r, starts: list[int]) -> Segments:
    rows = np.asarray(starts, np.int64)
    episode = np.asarray(r.episode[rows], np.int32)
    return Segments(episode=episode, start=np.asarray(r.timestep[rows], np.int32), step_index=rows,
                    policy=np.asarray(r.episode_policy[episode], np.int32), length=L)


def _mc(oracle, r, segments, seed=0, executor=None):
    scores, stats = compute_scores(["mc-advantage"], r, segments, model=oracle.model, alpha=oracle.alpha,
                                   config=CriticConfig(gamma=GAMMA, value_samples=N, seed=seed),
                                   monte_carlo=MonteCarloConfig(rollouts=K, horizon=H, seed=seed, bootstrap_samples=N),
                                   executor=executor)
    return scores["mc-advantage"], stats


def _critic_v(model, obs: np.ndarray, positions: np.ndarray, seed: int) -> np.ndarray:
    """The critic's V at ``obs (B, D)`` by hand: N actions a = tanh(μ + σ ε), ε keyed by position, mean of the twin Qs."""
    import torch

    from pplkit.label.step_noise import STREAM_VALUE_ACTIONS, StepNoise

    act_dim = model.action_space.shape[0]
    eps = StepNoise(seed, STREAM_VALUE_ACTIONS, N, act_dim).draw(positions)  # (B, N, A)
    with torch.no_grad():
        o = torch.as_tensor(obs, dtype=torch.float32)
        mean, log_std, _ = model.actor.get_action_dist_params(o)
        a = torch.tanh(mean[:, None, :] + log_std.exp()[:, None, :] * eps)
        q1, q2 = model.critic(o.repeat_interleave(N, dim=0), a.reshape(-1, act_dim))
        return ((q1 + q2) / 2).reshape(len(obs), N).mean(dim=1).double().numpy()


def _hand_values(oracle, r, episode: int, keys: list[int], seed: int = 0) -> dict[int, tuple[float, float]]:
    """key → (V̂, Var V̂) of the states of one episode, from raw rollout returns and a hand-made bootstrap.

    The unit is built by hand (3 envs in lockstep, not the labeller's 8); the state after the
    episode's last step (key n_steps + episode) is its last row, restored and stepped.
    """
    T = r.n_steps
    keys_ = np.asarray(sorted(keys), np.int64)
    advance = keys_ >= T
    last_row = int(r.episode_offset[episode] + r.episode_length[episode] - 1)
    rows = np.where(advance, last_row, keys_)
    space = r.action_space
    job = ValueJob(unit=0, env_json=r.env.to_json(), sim_state=dict(r.sim_state_spec),
                   episode_seed=int(r.episode_seed[episode]), keys=keys_, states=np.asarray(r.sim_state[rows]),
                   observations=np.asarray(r.observations[rows]), timesteps=np.asarray(r.timestep[rows], np.int64),
                   advance=advance, actions=np.asarray(r.actions[rows]),
                   expected=np.repeat(np.asarray(r.final_observation)[episode][None], len(rows), axis=0),
                   rollouts=K, horizon=H, gamma=GAMMA, alpha=oracle.alpha, seed=seed, envs=3,
                   actor=ActorWeights.from_model(oracle.model), action_low=np.asarray(space.low, np.float32),
                   action_high=np.asarray(space.high, np.float32))
    out = run_value_job(job)
    assert np.all(out["discount"] == GAMMA ** H)  # HalfCheetah never terminates
    values = {}
    for i, key in enumerate(keys_):
        positions = i * K + np.arange(K)  # the bootstrap's draws are keyed by the position in the unit
        totals = out["hard"][i] + GAMMA ** H * _critic_v(oracle.model, out["final_obs"][i], positions, seed)
        values[int(key)] = (float(np.mean(totals)), float(np.var(totals, ddof=1) / K))
    if advance.any():
        assert np.nanmax(out["restore_error"]) == 0.0  # the state after the end is reached bit for bit
    return values


def test_scores_and_stderr_equal_a_hand_recomputation_from_per_state_values(loaded):
    """Segments of episode 0 at t = 0, 6 (its s_0 is the first one's s_L) and 24 (ends at the episode's end)."""
    oracle, r = loaded
    T = r.n_steps
    got, stats = _mc(oracle, r, _segments(r, [0, 6, 24]))
    v = _hand_values(oracle, r, 0, [0, 6, 12, 24, T + 0])
    rewards = np.asarray(r.rewards, np.float64)
    for i, (t0, end) in enumerate([(0, 6), (6, 12), (24, T + 0)]):
        partial = sum(GAMMA ** k * rewards[t0 + k] for k in range(L))
        want = partial + GAMMA ** L * v[end][0] - v[t0][0]
        assert got.values[i] == pytest.approx(want, rel=1e-6, abs=1e-6)
        assert got.stderr[i] == pytest.approx(math.sqrt(v[t0][1] + GAMMA ** (2 * L) * v[end][1]), rel=1e-5)
    assert stats.mc_states == 5 and stats.mc_env_steps == 5 * K * H + K  # + one recorded step to reach s_T
    assert got.run["restore_checked"] == 1 and got.run["restore_max_abs_error"] == 0.0


def test_the_same_seed_gives_the_same_scores_whatever_the_executor_and_another_seed_others(loaded):
    oracle, r = loaded
    seg = _segments(r, [0, 40, 70, 95])
    a, _ = _mc(oracle, r, seg, seed=0)
    b, _ = _mc(oracle, r, seg, seed=0, executor=LocalExecutor())
    c, _ = _mc(oracle, r, seg, seed=1)
    np.testing.assert_array_equal(a.values, b.values)
    np.testing.assert_array_equal(a.stderr, b.stderr)
    assert np.all(np.abs(a.values - c.values) > 1e-9)
    assert c.run["stream"] == [1, 7, "state key", "rollout"]


def test_the_flip_probabilitys_variance_counts_shared_states_by_hand():
    """S = P + g V̂(s_L) − V̂(s_0): segments 0 → 1 → 2 chained (each one's s_L the next's s_0), 3 apart."""
    g = 0.5
    var = np.array([1.0, 2.0, 3.0, 4.0, 5.0, 6.0])  # states 0..5
    first, last = np.array([0, 1, 2, 4]), np.array([1, 2, 3, 5])
    seg = Segments(episode=np.zeros(4, np.int32), start=np.zeros(4, np.int32), step_index=np.arange(4), policy=np.zeros(4, np.int32),
                   length=3)
    s = StateValueScores("mc-advantage", np.zeros(4), None, seg, None, first=first, last=last, state_var=var, gamma_L=g)
    a, b = np.array([0, 0, 1, 0, 2]), np.array([1, 2, 0, 3, 2])
    var_seg = var[first] + g * g * var[last]  # 1 + 0.25·2 = 1.5, 2 + 0.75 = 2.75, 3 + 1 = 4, 5 + 1.5 = 6.5
    want = [
        var_seg[0] + var_seg[1] - 2 * (g * -1 * var[1]),  # a's s_L = b's s_0: Cov = −g Var(1)
        var_seg[0] + var_seg[2],  # no shared state
        var_seg[1] + var_seg[0] - 2 * (-1 * g * var[1]),  # the same, the other way round
        var_seg[0] + var_seg[3],
        0.0,  # a segment against itself
    ]
    np.testing.assert_allclose(s.difference_variance(a, b), want)
    assert want[0] == pytest.approx(1.5 + 2.75 + 2.0)


def test_stored_flip_probability_is_the_normal_tail_of_the_stderr(cheetah):
    """Pairs sharing no state: Var(S_a − S_b) = SE_a² + SE_b², flip = Φ(−|ΔS|/sd), from the file by hand."""
    from pplkit.storage.labels import read_labels

    labels = read_labels(cheetah / "labels.h5")
    assert labels.label_score == "mc-advantage"
    s, se = labels.scores["mc-advantage"], labels.scores_stderr["mc-advantage"]
    start, episode = np.asarray(labels.segment_step_index), np.asarray(labels.segment_episode)
    checked = 0
    for a, b, flip in zip(labels.pair_a, labels.pair_b, labels.flip_probability):
        chained = episode[a] == episode[b] and abs(int(start[a]) - int(start[b])) == L
        if chained:
            continue
        sd = math.hypot(se[a], se[b])
        assert flip == pytest.approx(0.5 * math.erfc(abs(s[a] - s[b]) / sd / math.sqrt(2)), rel=1e-9, abs=1e-12)
        checked += 1
    assert checked >= 50


def test_scores_equal_the_audits_ground_truth_for_the_same_k_h_and_seed(cheetah, tmp_path):
    out = tmp_path / "audit"
    result = runner.invoke(app, ["audit", str(cheetah / "labels.h5"), "--oracle", str(cheetah / "zoo"), "--pairs", "20",
                                 "--rollouts", str(K), "--horizon", str(H), "--seed", "0", "--bootstrap-samples", str(N),
                                 "--out", str(out)])
    assert result.exit_code == 0, result.output
    seg = pd.read_csv(out / "segments.csv")
    assert len(seg) >= 8
    # the critic's tail is batched with other states by the audit: float32 rounding, times γ^H
    np.testing.assert_allclose(seg["score:mc-advantage"], seg["truth"], rtol=1e-6, atol=1e-7)
    from pplkit.storage.labels import read_labels

    stderr = np.asarray(read_labels(cheetah / "labels.h5").scores_stderr["mc-advantage"])[seg["segment"]]
    np.testing.assert_allclose(stderr, seg["truth_se"], rtol=1e-5)
    report = json.loads((out / "audit.json").read_text())
    assert report["models"]["mc-advantage"]["agreement"]["all"]["rate"] == 1.0  # the same rollouts: the same order


def test_provenance_records_k_h_the_stream_and_the_env_steps(cheetah):
    from pplkit.storage.labels import read_labels

    labels = read_labels(cheetah / "labels.h5")
    prov = labels.provenance
    mc = prov["scores"]["mc_advantage"]
    assert (mc["rollouts"], mc["horizon"], mc["seed"], mc["bootstrap_samples"]) == (K, H, 0, N)
    assert mc["stream"] == [0, 7, "state key", "rollout"] == prov["seeds"]["streams"]["mc_rollouts"]
    assert (prov["config"]["mc_rollouts"], prov["config"]["mc_horizon"]) == (K, H)
    # the distinct states the 12 segments read, by hand: starts, and the row after each (or the episode's end)
    T = int(prov["rollouts"]["n_steps"])
    starts = np.asarray(labels.segment_step_index)
    ends = [t + L if (t % EPISODE) + L < EPISODE else T + t // EPISODE for t in starts.tolist()]
    states = set(starts.tolist()) | set(ends)
    after_end = sum(1 for s in states if s >= T)
    assert mc["states"] == len(states) and mc["states_terminal"] == 0
    assert mc["env_steps"] == mc["env_steps_bound"] == len(states) * K * H + after_end * K
    assert "mc-advantage" in prov["scores"]["stderr"] and "mc-advantage" in prov["scores"]["models"]


def test_without_mc_advantage_nothing_is_rolled_out(cheetah, tmp_path):
    run_cli(["label", str(cheetah / "rollouts.h5"), "--oracle", str(cheetah / "zoo"), "--score", "advantage",
             "--segments", "4", "--segment-length", str(L), "--value-samples", str(N), "--out", str(tmp_path / "l.h5")])
    from pplkit.storage.labels import read_labels

    labels = read_labels(tmp_path / "l.h5")
    assert labels.provenance["scores"]["mc_advantage"] is None and "mc-advantage" not in labels.scores


# --- refusals: one error line, exit 2, nothing written ------------------------------------------

def _refused(result, fragment):
    assert result.exit_code == 2, result.output
    lines = [line for line in result.output.splitlines() if line.strip()]
    assert lines[0].startswith("error:") and fragment in result.output, result.output
    assert "Traceback" not in result.output


def _label(cheetah, out, *extra, rollouts=None, oracle=True):
    return runner.invoke(app, ["label", str(rollouts or cheetah / "rollouts.h5"),
                               *(["--oracle", str(cheetah / "zoo")] if oracle else []), "--segments", "4",
                               "--segment-length", str(L), "--out", str(out), *extra])


@pytest.mark.parametrize("argv, fragment", [
    (["--score", "mc-advantage", "--mc-rollouts", "1"], "--mc-rollouts"),
    (["--score", "mc-advantage", "--mc-horizon", "0"], "--mc-horizon"),
    (["--score", "mc-advantage", "--mc-rollouts", "10000", "--mc-horizon", "100000"], "8,000,000,000 env steps"),
    (["--score", "mc-advantage", "--myopic-gamma", "0.9"], "--myopic-gamma"),
])
def test_bad_settings_are_refused(cheetah, tmp_path, argv, fragment):
    _refused(_label(cheetah, tmp_path / "x.h5", *argv), fragment)
    assert not (tmp_path / "x.h5").exists()


def test_an_absurd_request_is_refused_with_the_env_steps_it_needs(cheetah, tmp_path):
    """Within the per-option ranges, but 2 × 5,000 segments × 1,000 × 1,000 = 10^10 env steps."""
    result = _label(cheetah, tmp_path / "x.h5", "--score", "mc-advantage", "--segments", "5000", "--mc-rollouts", "1000",
                    "--mc-horizon", "1000")
    _refused(result, "10,000,000,000 env steps")
    assert "--mc-horizon" in result.output


def test_rollouts_without_states_and_labels_without_an_oracle_are_refused(cheetah, tmp_path):
    run_cli(["record", "--zoo", str(cheetah / "zoo"), "--policy", "0.2", "--episodes", "1", "--no-sim-state",
             "--out", str(tmp_path / "r.h5")])
    result = _label(cheetah, tmp_path / "x.h5", "--score", "mc-advantage", rollouts=tmp_path / "r.h5")
    _refused(result, "--no-sim-state")
    assert "sim_state" in result.output
    _refused(_label(cheetah, tmp_path / "y.h5", "--score", "mc-advantage,reward", oracle=False), "need an oracle")
    assert not (tmp_path / "x.h5").exists() and not (tmp_path / "y.h5").exists()


@pytest.mark.slow
def test_units_in_worker_processes_give_the_same_file(cheetah, tmp_path):
    from pplkit.executor import ProcessExecutor
    from pplkit.label.labeller import LabelConfig, label_rollouts
    from pplkit.oracle.zoo_models import load_oracle
    from pplkit.storage.labels import read_labels

    config = LabelConfig(scores=("mc-advantage", "advantage", "reward"), segments=12, segment_length=L, pairing="dense",
                         gamma=GAMMA, value_samples=N, mc_rollouts=K, mc_horizon=H)
    seen = []
    with ProcessExecutor(2) as ex:
        labels = label_rollouts(config, cheetah / "rollouts.h5", load_oracle(cheetah / "zoo"), tmp_path / "p.h5",
                                executor=ex, mc_progress=lambda done, total: seen.append((done, total)))
    here = read_labels(cheetah / "labels.h5")
    np.testing.assert_array_equal(labels.scores["mc-advantage"], here.scores["mc-advantage"])
    np.testing.assert_array_equal(labels.scores_stderr["mc-advantage"], here.scores_stderr["mc-advantage"])
    assert seen[0][0] == 0 and seen[-1][0] == seen[-1][1] > 0
