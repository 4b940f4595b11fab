"""Behaviour-policy kinds: sampled actions and their exact log-probs against hand computations."""

from __future__ import annotations

import math

import gymnasium as gym
import numpy as np
import pytest
import torch
from stable_baselines3 import SAC

from pplkit.actions import ActionScaler
from pplkit.errors import PplkitError
from pplkit.record.policies import (
    CallablePolicy,
    DeterministicPolicy,
    GaussianNoisePolicy,
    PolicyOutput,
    RandomPolicy,
    SACPolicy,
    behaviour_policy_id,
    censored_gaussian_log_prob,
)


class BoxEnv(gym.Env):
    """A do-nothing env with Box(2,) observations and a chosen action Box (to build SAC models)."""

    def __init__(self, low, high) -> None:
        self.observation_space = gym.spaces.Box(-1.0, 1.0, (2,), np.float32)
        self.action_space = gym.spaces.Box(np.asarray(low, np.float32), np.asarray(high, np.float32))

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        return np.zeros(2, np.float32), {}

    def step(self, action):
        return np.zeros(2, np.float32), 0.0, False, False, {}


def sac_model(low=(-1, -1, -1), high=(1, 1, 1), seed=0) -> SAC:
    torch.set_num_threads(1)
    return SAC("MlpPolicy", BoxEnv(low, high), policy_kwargs=dict(net_arch=[16, 16]), buffer_size=10, seed=seed, device="cpu")


UNIT = sac_model()
SKEWED = sac_model(low=(-2, 0, -1), high=(2, 4, 1))  # non-unit Box: the Jacobian term matters
OBS = np.random.default_rng(0).uniform(-1, 1, (64, 2)).astype(np.float32)


def sb3_log_prob(model: SAC, obs: np.ndarray, actions: np.ndarray) -> np.ndarray:
    """SB3's own log-prob of env-unit actions (scaled to [-1, 1] the way SB3 scales them)."""
    with torch.no_grad():
        mean, log_std, _ = model.actor.get_action_dist_params(torch.as_tensor(obs))
        unit = torch.as_tensor(model.policy.scale_action(actions))
        return model.actor.action_dist.proba_distribution(mean, log_std).log_prob(unit).numpy()


def phi(x: float) -> float:
    return 0.5 * (1.0 + math.erf(x / math.sqrt(2.0)))


# ---------------------------------------------------------------- sac


def test_sac_log_prob_is_sb3s_density_of_the_action_taken():
    policy = SACPolicy(UNIT)
    out = policy.act(OBS, torch.Generator().manual_seed(1))
    assert out.actions.shape == (64, 3) and out.log_prob.shape == (64,) and out.actions.dtype == np.float32
    np.testing.assert_allclose(out.log_prob, sb3_log_prob(UNIT, OBS, out.actions), atol=1e-5)
    # independent of SB3: Normal density of atanh(a) minus the tanh correction, in float64
    a = out.actions.astype(np.float64)
    u = np.arctanh(a)
    mean, log_std = out.dist_mean.astype(np.float64), out.dist_log_std.astype(np.float64)
    gauss = -0.5 * ((u - mean) / np.exp(log_std)) ** 2 - log_std - 0.5 * math.log(2 * math.pi)
    hand = gauss.sum(1) - np.log(1 - a**2 + 1e-6).sum(1)
    np.testing.assert_allclose(out.log_prob, hand, atol=1e-3)
    # the stored parameters are SB3's pre-tanh mean and clamped log-std
    with torch.no_grad():
        mean_t, log_std_t, _ = UNIT.actor.get_action_dist_params(torch.as_tensor(OBS))
    # to float32 rounding, not bit for bit: the batched and the one-shot forward may take different
    # BLAS kernels on some CPUs (3e-8 apart on an AMD EPYC host)
    np.testing.assert_allclose(out.dist_mean, mean_t.numpy(), rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(out.dist_log_std, log_std_t.numpy(), rtol=1e-6, atol=1e-6)


def test_sac_samples_follow_the_squashed_gaussian():
    policy = SACPolicy(UNIT)
    obs = np.repeat(OBS[:1], 20000, axis=0)
    out = policy.act(obs, torch.Generator().manual_seed(2))
    u = np.arctanh(np.clip(out.actions.astype(np.float64), -1 + 1e-7, 1 - 1e-7))
    np.testing.assert_allclose(u.mean(0), out.dist_mean[0], atol=0.05)
    np.testing.assert_allclose(u.std(0), np.exp(out.dist_log_std[0]), rtol=0.05)


def test_sac_in_a_non_unit_box_includes_the_jacobian():
    policy = SACPolicy(SKEWED)
    out = policy.act(OBS, torch.Generator().manual_seed(3))
    low, high = SKEWED.action_space.low, SKEWED.action_space.high
    assert np.all(out.actions >= low) and np.all(out.actions <= high)
    jac = np.log((high - low) / 2).sum()  # log 2 + log 2 + log 1
    assert jac == pytest.approx(2 * math.log(2))
    np.testing.assert_allclose(out.log_prob, sb3_log_prob(SKEWED, OBS, out.actions) - jac, atol=1e-4)
    np.testing.assert_allclose(policy.log_prob(OBS, out.actions), out.log_prob, atol=1e-6)


def test_saturated_action_scores_like_sb3():
    policy = SACPolicy(UNIT)
    actions = np.array([[1.0, -1.0, 0.0]] * 4, np.float32)
    lp = policy.log_prob(OBS[:4], actions)
    np.testing.assert_allclose(lp, sb3_log_prob(UNIT, OBS[:4], actions), rtol=1e-5)
    assert np.all(np.isfinite(lp))


def test_next_to_saturation_the_label_is_the_density_of_the_stored_action_not_of_sb3s_rescaled_one():
    """docs/RECORDING.md: in a [-1, 1] Box the label is SB3's log_prob of the action as stored; SB3's
    ``scale_action`` (2·((a+1)/2) − 1 in float32) moves an action within 2e-5 of ±1, and the inverse
    tanh magnifies that, so SB3's own recomputation through it is off there and ours is not."""
    policy = SACPolicy(UNIT)
    obs = OBS[:1]
    mean, log_std = policy.dist_params(obs)
    actions = np.array([[-0.98984027, 0.99999946, -0.9643643]], np.float32)  # a saturated dimension, from the demo
    ours = policy.score(actions, mean, log_std)
    with torch.no_grad():
        dist = UNIT.actor.action_dist.proba_distribution(torch.as_tensor(mean), torch.as_tensor(log_std))
        as_stored = dist.log_prob(torch.as_tensor(actions)).numpy()
    rescaled = sb3_log_prob(UNIT, obs, actions)
    assert UNIT.policy.scale_action(actions)[0, 1] != actions[0, 1]  # SB3's affine map is not the identity here
    a, m, s = actions.astype(np.float64), mean.astype(np.float64), np.exp(log_std.astype(np.float64))
    exact = ((-0.5 * ((np.arctanh(a) - m) / s) ** 2 - np.log(s) - 0.5 * math.log(2 * math.pi)).sum(1)
             - np.log(1 - a**2 + 1e-6).sum(1))
    np.testing.assert_allclose(ours, as_stored, atol=1e-5)
    np.testing.assert_allclose(ours, exact, atol=2e-4)
    assert abs(float(rescaled[0] - exact[0])) > 10 * abs(float(ours[0] - exact[0]))


def test_same_generator_seed_same_actions():
    policy = SACPolicy(UNIT)
    a = policy.act(OBS, torch.Generator().manual_seed(7)).actions
    b = policy.act(OBS, torch.Generator().manual_seed(7)).actions
    c = policy.act(OBS, torch.Generator().manual_seed(8)).actions
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)
    with pytest.raises(ValueError, match="Generator"):
        policy.act(OBS)


def test_global_torch_rng_is_not_consumed():
    torch.manual_seed(0)
    before = torch.rand(1)
    torch.manual_seed(0)
    SACPolicy(UNIT).act(OBS, torch.Generator().manual_seed(1))
    assert torch.equal(torch.rand(1), before)


# ---------------------------------------------------------------- gaussian-noise


def test_censored_gaussian_log_prob_by_hand():
    sigma = 0.3
    centre = np.array([[0.5, 0.5, -0.9]])
    actions = np.array([[0.2, 1.0, -1.0]])  # interior, clipped high, clipped low
    got = censored_gaussian_log_prob(centre, sigma, actions)
    inside = -0.5 * ((0.2 - 0.5) / sigma) ** 2 - math.log(sigma) - 0.5 * math.log(2 * math.pi)
    high = math.log(1 - phi((1 - 0.5) / sigma))
    low = math.log(phi((-1 + 0.9) / sigma))
    assert got[0] == pytest.approx(inside + high + low, abs=1e-9)


def test_gaussian_noise_policy_actions_and_log_probs():
    policy = GaussianNoisePolicy(UNIT, sigma=0.3)
    out = policy.act(OBS, torch.Generator().manual_seed(4))
    with torch.no_grad():
        mean, _, _ = UNIT.actor.get_action_dist_params(torch.as_tensor(OBS))
    np.testing.assert_allclose(out.dist_mean, torch.tanh(mean).numpy(), atol=1e-6)  # the centre tanh μ(s)
    np.testing.assert_allclose(out.dist_log_std, math.log(0.3), atol=1e-7)
    assert np.all(np.abs(out.actions) <= 1.0)
    c = out.dist_mean.astype(np.float64)
    a = out.actions.astype(np.float64)
    per_dim = np.where(a >= 1, np.log(1 - np.vectorize(phi)((1 - c) / 0.3)),
                       np.where(a <= -1, np.log(np.vectorize(phi)((-1 - c) / 0.3)),
                                -0.5 * ((a - c) / 0.3) ** 2 - math.log(0.3) - 0.5 * math.log(2 * math.pi)))
    np.testing.assert_allclose(out.log_prob, per_dim.sum(1), atol=1e-4)


def test_gaussian_noise_clips_with_the_right_probability_mass():
    policy = GaussianNoisePolicy(UNIT, sigma=0.3)
    obs = np.repeat(OBS[:1], 40000, axis=0)
    out = policy.act(obs, torch.Generator().manual_seed(5))
    c = out.dist_mean[0].astype(np.float64)
    at_high = (out.actions >= 1.0).mean(0)
    at_low = (out.actions <= -1.0).mean(0)
    np.testing.assert_allclose(at_high, [1 - phi((1 - x) / 0.3) for x in c], atol=0.01)
    np.testing.assert_allclose(at_low, [phi((-1 - x) / 0.3) for x in c], atol=0.01)
    # a clipped dimension contributes log Φ, a finite mass, never a density
    clipped = np.any(np.abs(out.actions) >= 1.0, axis=1)
    assert clipped.any() and np.all(np.isfinite(out.log_prob))


def test_gaussian_noise_in_a_non_unit_box_sits_on_the_bounds():
    policy = GaussianNoisePolicy(SKEWED, sigma=0.8)
    out = policy.act(np.repeat(OBS[:4], 500, axis=0), torch.Generator().manual_seed(6))
    low, high = SKEWED.action_space.low, SKEWED.action_space.high
    assert np.all(out.actions >= low) and np.all(out.actions <= high)
    assert (out.actions == high).any() and (out.actions == low).any()
    unit = 2 * (out.actions.astype(np.float64) - low) / (high - low) - 1
    c = out.dist_mean.astype(np.float64)
    inside = -0.5 * ((unit - c) / 0.8) ** 2 - math.log(0.8) - 0.5 * math.log(2 * math.pi) - np.log((high - low) / 2)
    per_dim = np.where(out.actions >= high, np.log(1 - np.vectorize(phi)((1 - c) / 0.8)),
                       np.where(out.actions <= low, np.log(np.vectorize(phi)((-1 - c) / 0.8)), inside))
    np.testing.assert_allclose(out.log_prob, per_dim.sum(1), atol=1e-4)


@pytest.mark.parametrize("sigma", [0.0, -0.3, float("nan")])
def test_gaussian_noise_needs_positive_sigma(sigma):
    with pytest.raises(PplkitError, match="sigma must be positive"):
        GaussianNoisePolicy(UNIT, sigma=sigma)


# ---------------------------------------------------------------- random, deterministic, callable


def test_random_policy_is_uniform_with_minus_log_volume():
    space = gym.spaces.Box(np.array([-2, 0, -1], np.float32), np.array([2, 4, 1], np.float32))
    policy = RandomPolicy(space)
    out = policy.act(np.zeros((20000, 2), np.float32), torch.Generator().manual_seed(0))
    assert np.all(out.actions >= space.low) and np.all(out.actions <= space.high)
    np.testing.assert_allclose(out.actions.mean(0), [0, 2, 0], atol=0.05)
    np.testing.assert_allclose(out.log_prob, -math.log(4 * 4 * 2), rtol=1e-6)
    assert np.isnan(out.dist_mean).all() and np.isnan(out.dist_log_std).all()
    assert policy.log_prob(np.zeros((1, 2)), np.array([[3.0, 0, 0]], np.float32))[0] == -np.inf


def test_random_policy_needs_a_bounded_box():
    with pytest.raises(PplkitError, match="unbounded"):
        RandomPolicy(gym.spaces.Box(-np.inf, np.inf, (2,)))


def test_deterministic_policy_is_tanh_mean_without_density():
    policy = DeterministicPolicy(SKEWED)
    out = policy.act(OBS)
    with torch.no_grad():
        mean, _, _ = SKEWED.actor.get_action_dist_params(torch.as_tensor(OBS))
    np.testing.assert_allclose(out.actions, SKEWED.policy.unscale_action(torch.tanh(mean).numpy()), atol=1e-6)
    assert np.isnan(out.log_prob).all() and np.isnan(out.dist_mean).all()
    np.testing.assert_array_equal(policy.act(OBS).actions, out.actions)


def test_callable_policy_bare_actions_and_full_output():
    space = gym.spaces.Box(-1, 1, (3,), np.float32)
    bare = CallablePolicy(lambda obs: np.tile(obs[:, :1], (1, 3)) * 0.5, space)
    out = bare.act(OBS)
    np.testing.assert_allclose(out.actions[:, 2], OBS[:, 0] * 0.5)
    assert np.isnan(out.log_prob).all() and bare.kind == "deterministic"

    def full(obs):
        n = len(obs)
        return PolicyOutput(np.zeros((n, 3)), np.full(n, -2.0), np.zeros((n, 3)), np.ones((n, 3)))

    out = CallablePolicy(full, space, kind="sac").act(OBS)
    assert out.log_prob.dtype == np.float32 and np.all(out.log_prob == -2.0)


def test_scaler_round_trip_and_identity_for_unit_boxes():
    unit = ActionScaler(gym.spaces.Box(-1, 1, (2,), np.float32))
    a = np.array([[0.3, -0.99999994]], np.float32)
    assert unit.unscale(a) is not None and np.array_equal(unit.unscale(a), a) and unit.log_jacobian == 0.0
    skew = ActionScaler(gym.spaces.Box(np.array([0, -3], np.float32), np.array([1, 3], np.float32)))
    np.testing.assert_allclose(skew.scale(skew.unscale(a)), a, atol=1e-6)
    assert skew.log_jacobian == pytest.approx(math.log(0.5) + math.log(3))


def test_policy_ids():
    assert behaviour_policy_id("sac-step1000-sr0.50", "sac") == "sac-step1000-sr0.50"
    assert behaviour_policy_id("sac-step1000-sr0.50", "gaussian-noise", 0.3) == "sac-step1000-sr0.50+gauss0.30"
    assert behaviour_policy_id("x", "gaussian-noise", 0.125) == "x+gauss0.125"
    assert behaviour_policy_id("x", "deterministic") == "x+det"
    assert behaviour_policy_id("x", "random") == "random"
    with pytest.raises(PplkitError, match="unknown policy kind"):
        behaviour_policy_id("x", "greedy")


def test_not_a_sac_model():
    with pytest.raises(PplkitError, match="not an SB3 SAC model"):
        SACPolicy(object())


# ---------------------------------------------------------------- numpy forward of the actor


def sb3_dist_params(model: SAC, obs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    with torch.no_grad():
        mean, log_std, _ = model.actor.get_action_dist_params(torch.as_tensor(obs))
    return mean.numpy(), log_std.numpy()


class WideEnv(BoxEnv):
    def __init__(self) -> None:
        super().__init__((-1,) * 4, (1,) * 4)
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (39,), np.float32)  # Meta-World's size


@pytest.mark.parametrize("kwargs", [dict(), dict(net_arch=[64, 32], activation_fn=torch.nn.Tanh), dict(net_arch=[])])
def test_numpy_actor_equals_sb3_to_float32_rounding(kwargs):
    from pplkit.record.numpy_actor import NumpyActor

    model = SAC("MlpPolicy", WideEnv(), policy_kwargs=kwargs, buffer_size=10, seed=1, device="cpu")
    actor = NumpyActor.from_sb3(model.actor)
    assert actor is not None
    with torch.no_grad():  # a head pushed past both clamps
        model.actor.log_std.bias[:2] = torch.tensor([40.0, -60.0])
    obs = np.random.default_rng(1).normal(0, 3, (9, 39)).astype(np.float32)
    mean, log_std = actor(obs)
    ref_mean, ref_log_std = sb3_dist_params(model, obs)
    assert mean.dtype == log_std.dtype == np.float32 and mean.shape == (9, 4)
    np.testing.assert_allclose(mean, ref_mean, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(log_std, ref_log_std, rtol=1e-5, atol=1e-6)
    assert log_std[:, 0].max() == 2.0 and log_std[:, 1].min() == -20.0  # SB3's LOG_STD_MAX / MIN
    # the weights are views: a model trained further is seen as it is now
    with torch.no_grad():
        model.actor.mu.bias += 1.0
    np.testing.assert_allclose(actor(obs)[0], mean + 1.0, rtol=1e-5, atol=1e-5)


def test_numpy_actor_covers_only_what_it_can_and_the_policy_falls_back():
    from pplkit.record.numpy_actor import NumpyActor

    elu = SAC("MlpPolicy", WideEnv(), policy_kwargs=dict(net_arch=[8], activation_fn=torch.nn.ELU), buffer_size=10,
              seed=0, device="cpu")
    assert NumpyActor.from_sb3(elu.actor) is None
    sde = SAC("MlpPolicy", WideEnv(), use_sde=True, policy_kwargs=dict(net_arch=[8]), buffer_size=10, seed=0, device="cpu")
    assert NumpyActor.from_sb3(sde.actor) is None
    policy = SACPolicy(elu)
    assert policy.numpy_actor is None
    obs = np.random.default_rng(2).normal(0, 1, (5, 39)).astype(np.float32)
    mean, log_std = policy.dist_params(obs)
    ref_mean, ref_log_std = sb3_dist_params(elu, obs)
    np.testing.assert_array_equal(mean, ref_mean)  # SB3's own forward, bit for bit
    np.testing.assert_array_equal(log_std, ref_log_std)
    assert SACPolicy(UNIT).numpy_actor is not None


@pytest.mark.slow
def test_scripted_expert_with_noise_stores_its_exact_censored_density(tmp_path):
    """``scripted``: the clipped Meta-World expert plus σ noise, scored like ``gaussian-noise``."""
    from pplkit.distributions import censored_gaussian_log_prob
    from pplkit.envs import make_env
    from pplkit.record.policies import ScriptedPolicy, behaviour_policy_id
    from pplkit.storage.rollouts import read_rollouts
    from tests.fixtures_zoo import run_cli

    env = make_env("drawer-open-v3", seed=0)
    policy = ScriptedPolicy("drawer-open-v3", env.action_space, sigma=0.3)
    obs, _ = env.reset()
    batch = np.stack([obs, obs]).astype(np.float32)
    out = policy.act(batch, torch.Generator().manual_seed(0))
    assert np.array_equal(out.dist_mean[0], out.dist_mean[1]) and np.abs(out.dist_mean).max() <= 1.0
    assert not np.array_equal(out.actions[0], out.actions[1])  # each row its own noise
    assert np.allclose(out.dist_log_std, np.log(0.3))
    want = censored_gaussian_log_prob(out.dist_mean, 0.3, out.actions.astype(np.float64))
    assert np.allclose(out.log_prob, want, atol=1e-6) and np.allclose(policy.log_prob(batch, out.actions), want, atol=1e-6)
    again = policy.act(batch, torch.Generator().manual_seed(0))
    assert np.array_equal(out.actions, again.actions)
    assert behaviour_policy_id("drawer-open-v3", "scripted", 0.3) == "scripted-drawer-open-v3+gauss0.30"
    path = tmp_path / "r.h5"
    run_cli(["record", "--env", "drawer-open-v3", "--policies", "scripted", "--noise", "0.2", "--episodes", "1",
             "--num-envs", "1", "--max-episode-steps", "60", "--out", str(path)])
    r = read_rollouts(path)
    assert r.policies[0].kind == "scripted" and r.policies[0].noise_sigma == 0.2
    assert r.policies[0].id == "scripted-drawer-open-v3+gauss0.20"
    lp = censored_gaussian_log_prob(r.dist_mean, 0.2, r.actions.astype(np.float64))
    assert np.allclose(lp, r.log_prob, atol=1e-5)
