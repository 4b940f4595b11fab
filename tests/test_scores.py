"""pplkit.label.scores: each score model against hand values and a slow per-segment reference."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from pplkit.actions import ActionScaler
from pplkit.distributions import gaussian_kl
from pplkit.distributions import squashed_log_prob as sb3_squashed_log_prob
from pplkit.errors import PplkitError
from pplkit.label.critic import CriticConfig, evaluate_kl, evaluate_values
from pplkit.label.discounting import EpisodeLayout, WindowWeights, future_kl, window_sums
from pplkit.label.scores import compute_scores, parse_score_models
from pplkit.label.segments import Segments, make_pairs, sample_segments
from pplkit.label.step_noise import STREAM_VALUE_ACTIONS, StepNoise
from tests.fixtures_rollouts import default_policies, synthetic_rollouts, tiny_sac

torch.set_num_threads(1)
ALPHA = 0.2


@pytest.fixture(scope="module")
def model():
    return tiny_sac(seed=3, alpha=ALPHA)


def segments_at(rollouts, episode, start, length):
    episode = np.asarray(episode, dtype=np.int32)
    start = np.asarray(start, dtype=np.int32)
    return Segments(episode=episode, start=start, step_index=rollouts.episode_offset[episode] + start,
                    policy=rollouts.episode_policy[episode], length=length)


# ---------------------------------------------------------------- reward and discounted sums


def test_reward_score_by_hand():
    r = synthetic_rollouts(lengths=(5, 4), rewards=np.array([1, 2, 3, 4, 5, 10, 20, 30, 40.0]))
    seg = segments_at(r, [0, 0, 1], [0, 2, 1], 3)
    scores, stats = compute_scores(["reward"], r, seg, config=CriticConfig(gamma=0.5))
    # 1 + 0.5·2 + 0.25·3; 3 + 0.5·4 + 0.25·5; 20 + 0.5·30 + 0.25·40
    assert scores["reward"].values.tolist() == [2.75, 6.25, 45.0]
    assert scores["reward"].stderr is None and stats.critic_pairs == 0


def test_suffix_sums_and_windows_match_loops_on_long_episodes():
    rng = np.random.default_rng(0)
    layout = EpisodeLayout.from_lengths([20000, 3, 1, 700])
    x = rng.normal(size=layout.n_steps)
    for q in (0.99, 1.0, 0.5):
        R = layout.suffix_sums(x, q)
        expected = np.zeros_like(x)
        for o, n in zip(layout.offset, layout.length):
            acc = 0.0
            for t in range(o + n - 1, o - 1, -1):
                acc = x[t] + q * acc
                expected[t] = acc
        np.testing.assert_allclose(R, expected, rtol=1e-10, atol=1e-10)
    # Windows deep inside the long episode: where Σ γ^u x_u / γ^t would have underflowed.
    first = np.array([0, 15000, 19936, 20000, 20004, 20004 + 636])
    L = 64
    sums = window_sums(x, layout, first[[0, 1, 2, 5]], L, 0.0, math.log(0.99))
    by_hand = [sum(0.99**k * x[f + k] for k in range(L)) for f in first[[0, 1, 2, 5]]]
    np.testing.assert_allclose(sums, by_hand, rtol=1e-10, atol=1e-10)


def test_future_kl_reverse_cumsum_against_a_hand_loop():
    rng = np.random.default_rng(1)
    layout = EpisodeLayout.from_lengths([6, 1, 4])
    kl = rng.uniform(0, 2, size=11)
    K = future_kl(kl, layout, 0.9)
    expected = np.zeros(11)
    for o, n in zip(layout.offset, layout.length):
        for t in range(o, o + n):
            expected[t] = sum(0.9**lag * kl[t + lag] for lag in range(1, o + n - t))
    np.testing.assert_allclose(K, expected, rtol=1e-12, atol=1e-12)
    # K = γ (KL_{t+1} + K_{t+1}) inside an episode, 0 at the last recorded step.
    assert K[5] == 0 and K[6] == 0 and K[10] == 0
    assert K[2] == pytest.approx(0.9 * (kl[3] + K[3]))


# ---------------------------------------------------------------- KL


def test_gaussian_kl_by_hand_and_against_torch():
    # 1-D: log(σq/σp) + (σp² + (μp − μq)²) / (2σq²) − 1/2
    by_hand = math.log(1.2 / 0.5) + (0.25 + 0.25) / (2 * 1.44) - 0.5
    assert gaussian_kl([0.3], [math.log(0.5)], [-0.2], [math.log(1.2)]) == pytest.approx(by_hand, rel=1e-12)
    rng = np.random.default_rng(2)
    mp, mq = rng.normal(size=(2, 5, 4))
    lp, lq = rng.uniform(-1.5, 0.5, size=(2, 5, 4))
    ref = torch.distributions.kl_divergence(
        torch.distributions.Normal(torch.tensor(mp), torch.tensor(np.exp(lp))),
        torch.distributions.Normal(torch.tensor(mq), torch.tensor(np.exp(lq))),
    ).sum(-1).numpy()
    np.testing.assert_allclose(gaussian_kl(mp, lp, mq, lq), ref, rtol=1e-12)


def test_kl_is_invariant_under_tanh_monte_carlo():
    # E_{a ~ tanh N(μp,σp)}[log p(a) − log q(a)] with SB3's squashed densities = the pre-tanh KL.
    mp, lp, mq, lq = np.array([[0.4, -0.3]]), np.array([[-0.7, -1.0]]), np.array([[0.0, 0.2]]), np.array([[-0.3, -0.5]])
    gen = torch.Generator().manual_seed(0)
    n = 400_000
    u = torch.tensor(mp) + torch.tensor(np.exp(lp)) * torch.randn((n, 2), generator=gen, dtype=torch.float64)
    a = torch.tanh(u)
    # Stay away from SB3's clamp at |a| → 1 (σ small enough here that it never binds).
    assert float(a.abs().max()) < 1 - 1e-6
    lp_p = sb3_squashed_log_prob(torch.tensor(mp).expand(n, 2), torch.tensor(lp).expand(n, 2), a)
    lp_q = sb3_squashed_log_prob(torch.tensor(mq).expand(n, 2), torch.tensor(lq).expand(n, 2), a)
    diff = (lp_p - lp_q).numpy()
    closed = float(gaussian_kl(mp, lp, mq, lq)[0])
    se = diff.std() / math.sqrt(n)
    assert abs(diff.mean() - closed) < 4 * se + 1e-6, (diff.mean(), closed, se)


def _oracle_1d(model, obs_row):
    with torch.inference_mode():
        mean, log_std, _ = model.actor.get_action_dist_params(torch.tensor(obs_row[None, :]))
    return mean[0, 0].item(), log_std[0, 0].item()


def _oracle_log_prob(model_mean, model_log_std, a, dtype=torch.float64):
    a = torch.tensor(np.asarray(a)[:, None], dtype=dtype)
    n = len(a)
    return sb3_squashed_log_prob(torch.full((n, 1), model_mean, dtype=dtype),
                                 torch.full((n, 1), model_log_std, dtype=dtype), a).double().numpy()


def test_monte_carlo_kl_of_random_and_gaussian_noise_against_quadrature(model):
    policies = [default_policies()[1], default_policies()[2]]
    r = synthetic_rollouts(lengths=(3, 3), episode_policy=(0, 1), policies=policies, seed=5)
    config = CriticConfig(kl_samples=200_000, batch_size=1 << 21)
    kl = evaluate_kl(model, r, np.array([0, 3]), config)
    grid = np.linspace(-1, 1, 400_001)[1:-1]
    da = grid[1] - grid[0]
    # gaussian-noise at step 0: density φ inside (−1, 1), masses at ±1 (the documented surrogate).
    mu, ls = _oracle_1d(model, r.observations[0])
    c, sigma = float(r.dist_mean[0, 0]), 0.3
    phi = np.exp(-0.5 * ((grid - c) / sigma) ** 2) / (sigma * math.sqrt(2 * math.pi))
    inside = np.sum(phi * (np.log(phi) - _oracle_log_prob(mu, ls, grid))) * da
    p_hi = 0.5 * math.erfc((1 - c) / (sigma * math.sqrt(2)))
    p_lo = 0.5 * math.erfc((1 + c) / (sigma * math.sqrt(2)))
    # At a clipped bound SB3 clamps atanh at 1 − eps of the dtype: float32, as actions are stored.
    ends = _oracle_log_prob(mu, ls, [1.0, -1.0], dtype=torch.float32)
    surrogate = inside + p_hi * (math.log(p_hi) - ends[0]) + p_lo * (math.log(p_lo) - ends[1])
    assert kl[0] == pytest.approx(surrogate, abs=0.02)
    # random at step 3: uniform on [−1, 1]: ∫ ½ (log ½ − log π*(a)) da.
    mu, ls = _oracle_1d(model, r.observations[3])
    uniform = np.sum(0.5 * (math.log(0.5) - _oracle_log_prob(mu, ls, grid))) * da
    assert kl[1] == pytest.approx(uniform, abs=0.02)


# ---------------------------------------------------------------- critic pass


def test_step_noise_depends_only_on_the_step():
    noise = StepNoise(seed=9, stream=2, samples=5, act_dim=3)
    together = noise.draw(np.array([130, 3, 64, 3]))
    alone = torch.cat([StepNoise(9, 2, 5, 3).draw(np.array([s])) for s in (130, 3, 64, 3)])
    assert torch.equal(together, alone)
    assert torch.equal(together[1], together[3])
    assert not torch.equal(StepNoise(10, 2, 5, 3).draw(np.array([3])), alone[1:2])


def test_critic_split_equals_the_plain_critic(model):
    from pplkit.label.critic import CriticOnActions

    gen = torch.Generator().manual_seed(0)
    obs, acts = torch.randn((7, 3), generator=gen), torch.rand((7, 5, 1), generator=gen) * 2 - 1
    for reduce in ("mean", "min"):
        fast = CriticOnActions(model, reduce)
        assert fast.split
        with torch.inference_mode():
            q1, q2 = model.critic(obs[:, None].expand(7, 5, 3).reshape(35, 3), acts.reshape(35, 1))
            plain = ((q1 + q2) / 2 if reduce == "mean" else torch.minimum(q1, q2)).reshape(7, 5)
            torch.testing.assert_close(fast(obs, acts), plain, rtol=1e-5, atol=1e-6)


def _allocating_critic(model, obs, acts, reduce="mean"):
    """CriticOnActions without its workspace (autograd on: every layer allocates, as before buffers)."""
    from pplkit.label.critic import CriticOnActions

    with torch.enable_grad():
        return CriticOnActions(model, reduce)(obs, acts).detach()


def test_critic_workspace_is_bit_identical_to_allocating_layers(model):
    from pplkit.label.critic import CriticOnActions

    gen = torch.Generator().manual_seed(1)
    obs, acts = torch.randn((9, 3), generator=gen), torch.rand((9, 6, 1), generator=gen) * 2 - 1
    for reduce in ("mean", "min"):
        fast = CriticOnActions(model, reduce)
        with torch.inference_mode():
            got = fast(obs, acts)
        assert fast.work.nbytes > 0  # the workspace was used, not the allocating path
        assert torch.equal(got, _allocating_critic(model, obs, acts, reduce))


def test_critic_workspace_is_reused_and_leaks_nothing_between_batches(model):
    from pplkit.label.critic import CriticOnActions

    gen = torch.Generator().manual_seed(2)
    obs, acts = torch.randn((12, 3), generator=gen), torch.rand((12, 5, 1), generator=gen) * 2 - 1
    critic = CriticOnActions(model, "mean")
    with torch.inference_mode():
        critic(obs[:10], acts[:10])
        buffers = {k: b.data_ptr() for k, b in critic.work._buffers.items()}
        assert len(buffers) == 2 and critic.work.nbytes == 2 * 10 * 5 * 32 * 4  # (B·M, 32) float32: layer 0, layer 2
        for b in critic.work._buffers.values():
            b.fill_(float("nan"))  # what a previous batch left must never reach a result
        small = critic(obs[3:7], acts[3:7])
        assert {k: b.data_ptr() for k, b in critic.work._buffers.items()} == buffers  # the same memory, not new
        big = critic(obs, acts)  # larger than before: the buffers grow
        assert critic.work.nbytes == 2 * 12 * 5 * 32 * 4
    assert torch.equal(small, _allocating_critic(model, obs[3:7], acts[3:7]))
    assert torch.equal(big, _allocating_critic(model, obs, acts))
    assert not torch.isnan(small).any() and not torch.isnan(big).any()


def test_values_are_bit_identical_with_and_without_the_workspace(model, monkeypatch):
    """evaluate_values over several batches (the last one partial) gives the same floats as allocating layers."""
    import pplkit.label.critic as critic

    r = synthetic_rollouts(lengths=(40,), seed=4)
    steps = np.arange(40)
    unit = ActionScaler(r.action_space).scale(r.actions)
    config = CriticConfig(value_samples=16, batch_size=17 * 7)  # 7 states a batch: 6 batches, the last of 5
    reused = evaluate_values(model, ALPHA, r.observations, unit, steps, config)

    class Allocating(critic.CriticOnActions):
        def __call__(self, obs, actions):
            with torch.enable_grad():
                return super().__call__(obs, actions).detach()

    monkeypatch.setattr(critic, "CriticOnActions", Allocating)
    allocating = evaluate_values(model, ALPHA, r.observations, unit, steps, config)
    for x, y in zip(reused, allocating):
        np.testing.assert_array_equal(x, y)


def test_values_do_not_depend_on_batching(model):
    r = synthetic_rollouts(lengths=(40,), seed=1)
    steps = np.arange(40)
    unit = ActionScaler(r.action_space).scale(r.actions)
    big = evaluate_values(model, ALPHA, r.observations, unit, steps, CriticConfig(value_samples=16, batch_size=10_000))
    small = evaluate_values(model, ALPHA, r.observations, unit, steps, CriticConfig(value_samples=16, batch_size=17))
    for x, y in zip(big, small):
        np.testing.assert_allclose(x, y, rtol=1e-5, atol=1e-6)


def reference(model, rollouts, seg, gamma, N, q_reduce, seed, tail="bootstrap"):
    """CPL-style slow loop: every step of every segment on its own, with SB3's own distribution.

    The KL after an episode's end: none after a termination; after a truncation
    (``bootstrap``) the mean KL of the episode's last min(round(1/(1 − γ)), T) steps, forever."""
    scaler = ActionScaler(rollouts.action_space)
    noise = StepNoise(seed, STREAM_VALUE_ACTIONS, N, rollouts.actions.shape[1])
    reduce = (lambda q1, q2: (q1 + q2) / 2) if q_reduce == "mean" else torch.minimum
    end_of = EpisodeLayout(rollouts.episode_offset, rollouts.episode_length.astype(np.int64)).end_of

    def oracle_params(t):
        return model.actor.get_action_dist_params(torch.tensor(rollouts.observations[t:t + 1]))[:2]

    def kl(t):
        mean, log_std = oracle_params(t)
        return torch.distributions.kl_divergence(
            torch.distributions.Normal(torch.tensor(rollouts.dist_mean[t]), torch.tensor(rollouts.dist_log_std[t]).exp()),
            torch.distributions.Normal(mean[0], log_std[0].exp()),
        ).sum().item()

    out = {k: [] for k in ("advantage", "policy-regret", "advantage_se", "policy-regret_se", "v_first", "v_last")}
    with torch.inference_mode():
        for k in range(seg.n_segments):
            s_adv = s_pr = var_adv = var_pr = 0.0
            for j in range(seg.length):
                t = int(seg.step_index[k]) + j
                o = torch.tensor(rollouts.observations[t:t + 1])
                mean, log_std = oracle_params(t)
                eps = noise.draw(np.array([t]))[0]
                dist = model.actor.action_dist.proba_distribution(mean.expand(N, -1), log_std.expand(N, -1))
                u = mean + log_std.exp() * eps
                a = torch.tanh(u)
                log_pi = dist.log_prob(a, u).double()
                q = reduce(*model.critic(o.expand(N, -1), a))[:, 0].double()
                taken = torch.tensor(scaler.scale(rollouts.actions[t:t + 1]))
                q_taken = reduce(*model.critic(o, taken))[0, 0].item()
                v, v_soft = q.mean().item(), (q - ALPHA * log_pi).mean().item()
                end = int(end_of[t])
                K = sum(gamma**lag * kl(t + lag) for lag in range(1, end - t))
                episode = int(rollouts.episode[t])
                if tail == "bootstrap" and not rollouts.episode_terminated[episode]:
                    W = min(round(1 / (1 - gamma)), int(rollouts.episode_length[episode]))
                    level = max(0.0, sum(kl(u) for u in range(end - W, end)) / W)
                    K += sum(gamma ** (end - t + j) * level for j in range(5000))  # the geometric series, summed
                s_adv += gamma**j * (q_taken - v)
                s_pr += gamma**j * (q_taken - v_soft - ALPHA * K)
                var_adv += gamma ** (2 * j) * q.var().item() / N
                var_pr += gamma ** (2 * j) * (q - ALPHA * log_pi).var().item() / N
                if j == 0:
                    out["v_first"].append(v)
                if j == seg.length - 1:
                    out["v_last"].append(v)
            out["advantage"].append(s_adv)
            out["policy-regret"].append(s_pr)
            out["advantage_se"].append(math.sqrt(var_adv))
            out["policy-regret_se"].append(math.sqrt(var_pr))
    return {k: np.array(v) for k, v in out.items()}


@pytest.mark.parametrize("q_reduce,tail", [("mean", "bootstrap"), ("min", "bootstrap"), ("mean", "zero")])
def test_advantage_and_policy_regret_match_the_per_segment_reference(model, q_reduce, tail):
    r = synthetic_rollouts(lengths=(12, 9, 6), seed=2)
    seg = sample_segments(r.episode_offset, r.episode_length, r.episode_policy, r.policy_ids(), 8, 4, np.random.default_rng(0))
    config = CriticConfig(gamma=0.9, value_samples=8, q_reduce=q_reduce, seed=11, batch_size=50, truncation_tail=tail)
    scores, stats = compute_scores(["advantage", "policy-regret", "advantage-td"], r, seg, model=model, alpha=ALPHA, config=config)
    ref = reference(model, r, seg, 0.9, 8, q_reduce, 11, tail)
    for name in ("advantage", "policy-regret"):
        np.testing.assert_allclose(scores[name].values, ref[name], atol=1e-5, rtol=1e-5)
        np.testing.assert_allclose(scores[name].stderr, ref[name + "_se"], atol=1e-5, rtol=1e-4)
    # advantage-td by hand from the reference's V: Σ_{k<L−1} γ^k r + γ^(L−1) V(last) − V(first).
    rew = np.array([sum(0.9**j * float(r.rewards[s + j]) for j in range(3)) for s in seg.step_index])
    np.testing.assert_allclose(scores["advantage-td"].values, rew + 0.9**3 * ref["v_last"] - ref["v_first"], atol=1e-5)
    # One critic pass for the distinct covered steps, not one per segment step.
    covered = len(np.unique(seg.step_rows()))
    assert stats.value_states == covered and covered < seg.n_segments * seg.length
    # The entropy and KL terms matter here: the two regret models really differ.
    assert np.min(np.abs(scores["policy-regret"].values - scores["advantage"].values)) > 0.01
    assert stats.critic_pairs == covered * 9


def test_advantage_td_telescopes(model):
    r = synthetic_rollouts(lengths=(15,), seed=4)
    seg = segments_at(r, [0, 0, 0], [0, 3, 10], 5)
    config = CriticConfig(gamma=0.95, value_samples=6, seed=2)
    scores, _ = compute_scores(["advantage-td"], r, seg, model=model, alpha=ALPHA, config=config)
    unit = ActionScaler(r.action_space).scale(r.actions)
    _, v, v_var, _, _ = evaluate_values(model, ALPHA, r.observations, unit, np.arange(15), config)
    td = r.rewards.astype(np.float64) + 0.95 * np.append(v[1:], 0.0) - v  # r_t + γ V(s_{t+1}) − V(s_t)
    telescoped = [sum(0.95**k * td[s + k] for k in range(4)) for s in (0, 3, 10)]
    # (float32 critic batches of other shapes: equal to rounding)
    np.testing.assert_allclose(scores["advantage-td"].values, telescoped, atol=1e-6)
    se = [math.sqrt(0.95**8 * v_var[s + 4] + v_var[s]) for s in (0, 3, 10)]
    np.testing.assert_allclose(scores["advantage-td"].stderr, se, rtol=1e-5)


def test_difference_variance_counts_shared_steps(model):
    r = synthetic_rollouts(lengths=(14, 10), seed=6)
    seg = sample_segments(r.episode_offset, r.episode_length, r.episode_policy, r.policy_ids(), 12, 5, np.random.default_rng(3))
    config = CriticConfig(gamma=0.8, value_samples=5, seed=1)
    scores, _ = compute_scores(["advantage", "advantage-td"], r, seg, model=model, alpha=ALPHA, config=config)
    a, b = make_pairs(seg.n_segments, "dense")
    T = r.n_steps
    adv = scores["advantage"]
    for weights in (None, WindowWeights.myopic(0.8, 0.6, 5)):
        w = weights or adv.weights
        coef = np.zeros((seg.n_segments, T))
        for k in range(seg.n_segments):
            for j in range(5):
                coef[k, seg.step_index[k] + j] = math.exp(w.log_w0 + j * w.log_q)
        brute = ((coef[a] - coef[b]) ** 2) @ adv.term_var
        np.testing.assert_allclose(adv.difference_variance(a, b, weights), brute, rtol=1e-9, atol=1e-15)
    td = scores["advantage-td"]
    coef = np.zeros((seg.n_segments, T))
    for k in range(seg.n_segments):
        coef[k, seg.step_index[k]] -= 1.0
        coef[k, seg.step_index[k] + 4] += 0.8**4
    brute = ((coef[a] - coef[b]) ** 2) @ td.v_var
    np.testing.assert_allclose(td.difference_variance(a, b), brute, rtol=1e-9, atol=1e-15)
    # Reweighting with the plain discount gives back the scores.
    np.testing.assert_allclose(adv.reweighted(WindowWeights.discounted(0.8)), adv.values, rtol=1e-12)


# ---------------------------------------------------------------- errors


def test_score_model_errors(model):
    assert parse_score_models(["advantage,reward", "reward", " policy-regret"]) == ("advantage", "reward", "policy-regret")
    with pytest.raises(PplkitError, match="unknown score model 'regret'"):
        parse_score_models(["regret"])
    r = synthetic_rollouts(lengths=(8,))
    seg = segments_at(r, [0], [0], 4)
    with pytest.raises(PplkitError, match="need an oracle"):
        compute_scores(["advantage"], r, seg)
    det = synthetic_rollouts(lengths=(8,), policies=[default_policies()[3]])
    with pytest.raises(PplkitError, match="'sac-a\\+det', which is deterministic"):
        compute_scores(["policy-regret"], det, segments_at(det, [0], [0], 4), model=model, alpha=ALPHA)
    import gymnasium as gym

    wide = synthetic_rollouts(lengths=(8,), act_space=gym.spaces.Box(-1, 1, (4,), np.float32))
    with pytest.raises(PplkitError, match="action space"):
        compute_scores(["advantage"], wide, segments_at(wide, [0], [0], 4), model=model, alpha=ALPHA)
    # a CriticConfig is checked when built, so compute_scores never receives a bad one
    for bad, fragment in [(dict(gamma=1.5), r"gamma must be in \(0, 1\], got 1.5"),
                          (dict(gamma=0.0), r"gamma must be in \(0, 1\], got 0"),
                          (dict(value_samples=1), "value-samples must be ≥ 2, got 1"),
                          (dict(q_reduce="max"), "q-reduce must be one of mean, min, got 'max'"),
                          (dict(kl_samples=0), "kl-samples must be positive, got 0"),
                          (dict(batch_size=0), "batch-size must be positive, got 0"),
                          (dict(seed=-1), "seed must be in \\[0, 4294967295\\], got -1"),
                          (dict(truncation_tail="mean"), "truncation-tail must be one of bootstrap, zero, got 'mean'"),
                          (dict(tail_window=0), "tail-window must be positive, got 0"),
                          (dict(truncation_tail="zero", tail_window=10), "--tail-window only applies to --truncation-tail bootstrap")]:
        with pytest.raises(PplkitError, match=fragment):
            CriticConfig(**bad)
    assert CriticConfig(gamma=1.0).gamma == 1.0  # γ = 1 is a discount (policy-regret's bootstrap tail refuses it: LabelConfig)
