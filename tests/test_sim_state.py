"""Simulator state per step: a restored step repeats the recorded step exactly."""

from __future__ import annotations

import numpy as np
import pytest

from pplkit.envs import describe_env, make_env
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


@pytest.mark.parametrize("env_id", ["button-press-v3", "drawer-open-v3", "HalfCheetah-v5"])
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
