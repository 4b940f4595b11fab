"""Simulator state per step: a restored step repeats the recorded step exactly."""

from __future__ import annotations

import numpy as np
import pytest

from pplkit.envs import describe_env, make_env
from pplkit.export.config import ExportConfig
from pplkit.record.sim_state import SimStateSpec, capture, replay_reset, restore_step, sim_state_spec


def _record(env, spec, seed, steps, rng):
    """One episode by uniform random actions: per step (state, obs, action, next obs, reward, flags)."""
    obs = replay_reset(env, seed)
    rows = []
    for t in range(steps):
        state = np.empty(spec.size)
        capture(env, spec, state)
        action = rng.uniform(-1, 1, env.action_space.shape).astype(env.action_space.dtype)
        nxt, reward, term, trunc, info = env.step(action)
        rows.append((state, obs, action, nxt, reward, term, trunc, bool(info.get("success", False)), t))
        obs = nxt
        if term or trunc:
            break
    return rows


METAWORLD_SLOW = pytest.mark.slow  # Meta-World envs take seconds to build; Gymnasium's MuJoCo task runs in the fast lane


@pytest.mark.parametrize("env_id", [pytest.param("button-press-v3", marks=METAWORLD_SLOW),
                                    pytest.param("drawer-open-v3", marks=METAWORLD_SLOW), "HalfCheetah-v5"])
def test_a_restored_step_repeats_the_recorded_one_bit_for_bit(env_id):
    desc = describe_env(env_id, seed=0, max_episode_steps=150)
    env = make_env(desc)
    spec = sim_state_spec(env)
    assert spec is not None and spec.size == sum(spec.sizes) and spec.sizes[1] == env.unwrapped.model.nq
    rng = np.random.default_rng(0)
    episodes = {seed: _record(env, spec, seed, 150, rng) for seed in (11, 12)}
    fresh = make_env(desc)  # another process would build its own env from the description
    order = np.random.default_rng(1)
    for _ in range(8):
        seed = int(order.choice(list(episodes)))
        rows = episodes[seed]
        state, obs, action, nxt, reward, term, trunc, success, t = rows[int(order.integers(len(rows)))]
        restore_step(fresh, spec, state, obs, t, reset_seed=seed)
        again = np.empty(spec.size)
        capture(fresh, spec, again)
        np.testing.assert_array_equal(again, state)
        nxt2, reward2, term2, trunc2, info2 = fresh.step(action)
        np.testing.assert_array_equal(nxt2, nxt)
        assert (reward2, term2, trunc2, bool(info2.get("success", False))) == (reward, term, trunc, success)
    # The last step of an episode cut at 150 steps truncates again after a restore.
    state, obs, action, nxt, reward, term, trunc, success, t = episodes[11][-1]
    restore_step(fresh, spec, state, obs, t, reset_seed=11)
    assert fresh.step(action)[3] is True and trunc is True


def test_spec_round_trips_through_attributes_and_refuses_other_models():
    env = make_env(describe_env("button-press-v3", seed=0))
    spec = sim_state_spec(env)
    assert SimStateSpec.from_attrs(spec.to_attrs()) == spec
    other = make_env(describe_env("HalfCheetah-v5", seed=0))
    with pytest.raises(ValueError, match="component sizes"):
        restore_step(other, spec, np.zeros(spec.size), np.zeros(39), 0, reset_seed=0)


def test_classic_control_envs_have_no_simulator_state():
    assert sim_state_spec(make_env(describe_env("Pendulum-v1", seed=0))) is None


@pytest.mark.parametrize("env_id", [pytest.param("button-press-v3", marks=METAWORLD_SLOW), "HalfCheetah-v5"])
def test_recorded_files_restore_any_step(env_id, tmp_path):
    from pplkit.record import RecordConfig, random_behaviour, record_rollouts, scripted_behaviour
    from pplkit.storage.rollouts import read_rollouts

    desc = describe_env(env_id, max_episode_steps=60)
    probe = make_env(desc)
    behaviour = scripted_behaviour(desc, sigma=0.3) if env_id.endswith("-v3") else random_behaviour(probe.action_space)
    config = RecordConfig(policies=(behaviour.record.id,), episodes=3, seed=4, num_envs=2)
    record_rollouts(config, desc, behaviour, out=tmp_path / "r.h5")
    r = read_rollouts(tmp_path / "r.h5")
    assert r.sim_state is not None and r.sim_state.dtype == np.float64
    spec = SimStateSpec.from_attrs(r.sim_state_spec)
    assert r.sim_state.shape == (r.n_steps, spec.size) and spec == sim_state_spec(probe)
    env = make_env(r.env)  # the file's own description: its seed and time limit
    rng = np.random.default_rng(0)
    for i in rng.choice(r.n_steps, size=10, replace=False):
        e = int(r.episode[i])
        restore_step(env, spec, r.sim_state[i], r.observations[i], int(r.timestep[i]), reset_seed=int(r.episode_seed[e]))
        obs, reward, term, trunc, info = env.step(r.actions[i])
        last = i == r.episode_offset[e] + r.episode_length[e] - 1
        want = r.final_observation[e] if last else r.observations[i + 1]
        np.testing.assert_array_equal(np.asarray(obs, np.float32), want)
        assert np.float32(reward) == r.rewards[i] and (term, trunc) == (r.terminations[i], r.truncations[i])
        assert bool(info.get("success", False)) == r.success[i]


def test_sim_state_is_optional_and_absent_without_mujoco(tmp_path):
    from pplkit.record import RecordConfig, random_behaviour, record_rollouts
    from pplkit.storage.rollouts import read_rollouts

    pendulum = describe_env("Pendulum-v1", max_episode_steps=20)
    config = RecordConfig(policies=("random",), episodes=2)
    record_rollouts(config, pendulum, random_behaviour(make_env(pendulum).action_space), out=tmp_path / "p.h5")
    assert read_rollouts(tmp_path / "p.h5").sim_state is None
    cheetah = describe_env("HalfCheetah-v5", max_episode_steps=20)
    record_rollouts(RecordConfig(policies=("random",), episodes=2, sim_state=False), cheetah,
                    random_behaviour(make_env(cheetah).action_space), out=tmp_path / "c.h5")
    r = read_rollouts(tmp_path / "c.h5")
    assert r.sim_state is None and "sim_state" not in r.attrs


def test_exports_carry_the_states_and_the_loader_leaves_them_on_disk(tmp_path):
    from pplkit.export import export_hdf5
    from pplkit.label.labeller import LabelConfig, label_rollouts
    from pplkit.loader import load
    from pplkit.record import RecordConfig, random_behaviour, record_rollouts
    from pplkit.storage.rollouts import read_rollouts

    desc = describe_env("HalfCheetah-v5", max_episode_steps=80)
    record_rollouts(RecordConfig(policies=("random",), episodes=3), desc, random_behaviour(make_env(desc).action_space),
                    out=tmp_path / "r.h5")
    label_rollouts(LabelConfig(scores=("reward",), segments=20, segment_length=16), tmp_path / "r.h5", None, tmp_path / "l.h5")
    export_hdf5(ExportConfig(), tmp_path / "l.h5", tmp_path / "d.h5")
    r, exported = read_rollouts(tmp_path / "r.h5"), read_rollouts(tmp_path / "d.h5")
    np.testing.assert_array_equal(exported.sim_state, r.sim_state)
    assert exported.sim_state_spec == r.sim_state_spec
    ds = load(tmp_path / "d.h5")  # in RAM: batches never use the states, so they are not read in
    assert "steps/sim_state" not in ds._arrays and ds.sample(4, 0)["obs_a"].shape == (4, 16, 17)
