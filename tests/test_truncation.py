"""pplkit.label.truncation: the KL tail of policy-regret after a time-limited episode's end."""

from __future__ import annotations

import numpy as np
import pytest

from pplkit.errors import PplkitError
from pplkit.label.discounting import EpisodeLayout, future_kl
from pplkit.label.scores import PolicyRegretScore
from pplkit.label.segments import Segments
from pplkit.label.truncation import check_tail, default_window, describe, tail_rows, tail_values

GAMMA = 0.99


def test_constant_kl_gives_the_infinite_horizon_value_at_every_step():
    # KL ≡ c forever: the true K_t = Σ_{l≥1} γ^l c = c γ / (1 − γ) at every step.
    c, layout = 0.7, EpisodeLayout.from_lengths([300, 40])
    kl = np.full(layout.n_steps, c)
    C = tail_values(kl, layout.offset, layout.length, np.array([True, True]), GAMMA, "bootstrap", None)
    np.testing.assert_allclose(C, c / (1 - GAMMA), rtol=1e-12)
    K = future_kl(kl, layout, GAMMA, C)
    np.testing.assert_allclose(K, c * GAMMA / (1 - GAMMA), rtol=1e-10)
    # The zero tail loses γ^(T−t) of it: at the last step all of it.
    K0 = future_kl(kl, layout, GAMMA)
    assert K0[299] == 0 and K0[-1] == 0
    assert K0[0] == pytest.approx(c * GAMMA * (1 - GAMMA**299) / (1 - GAMMA), rel=1e-10)


def test_a_termination_has_no_future_and_the_window_is_the_episodes_last_steps():
    layout = EpisodeLayout.from_lengths([6, 3, 5])
    kl = np.arange(14, dtype=np.float64)
    open_end = np.array([True, True, False])
    C = tail_values(kl, layout.offset, layout.length, open_end, 0.5, "bootstrap", 4)
    # Episode 0: mean of rows 2..5 = 3.5, /(1 − 0.5); episode 1 is shorter than W: rows 6..8.
    assert C.tolist() == [3.5 / 0.5, 7.0 / 0.5, 0.0]
    K = future_kl(kl, layout, 0.5, C)
    # K_t by hand: Σ_{l=1}^{T−1−t} γ^l KL_{t+l} + γ^(T−t) C.
    for e, (o, n) in enumerate(zip(layout.offset, layout.length)):
        for t in range(o, o + n):
            expected = sum(0.5 ** (u - t) * kl[u] for u in range(t + 1, o + n)) + 0.5 ** (o + n - t) * C[e]
            assert K[t] == pytest.approx(expected, rel=1e-12)
    assert K[13] == 0.0  # terminated: K at its last step is exact 0
    assert tail_rows(layout.offset, layout.length, open_end, 4).tolist() == [False] * 2 + [True] * 7 + [False] * 5
    # Monte-Carlo KL can dip below 0; the tail does not (KL ≥ 0).
    assert tail_values(-kl, layout.offset, layout.length, open_end, 0.5, "bootstrap", 4).tolist() == [0.0, 0.0, 0.0]
    assert tail_values(kl, layout.offset, layout.length, open_end, 0.5, "zero", None).tolist() == [0.0, 0.0, 0.0]


def test_policy_regret_asks_for_the_tail_rows_of_episodes_with_segments():
    layout = EpisodeLayout.from_lengths([20, 20])
    seg = Segments(episode=np.array([0], np.int32), start=np.array([2], np.int32), step_index=np.array([2]),
                   policy=np.array([0], np.int32), length=3)
    plain = PolicyRegretScore().kl_steps(seg, layout)
    assert np.flatnonzero(plain).tolist() == list(range(3, 20))
    # A segment starting at the end: the tail window reaches back before it.
    late = Segments(episode=np.array([1], np.int32), start=np.array([17], np.int32), step_index=np.array([37]),
                    policy=np.array([0], np.int32), length=3)
    mask = PolicyRegretScore().kl_steps(late, layout, np.array([True, True]), 10)
    assert np.flatnonzero(mask).tolist() == list(range(30, 40))  # episode 0 has no segment: nothing there


def ar1_kl(rng: np.random.Generator, episodes: int, steps: int, phi: float = 0.9, sd: float = 0.3) -> np.ndarray:
    """A positive, autocorrelated KL process: level_e · exp(x_t), x a stationary AR(1) of marginal sd ``sd``,
    each episode at its own level (a policy of its own)."""
    level = np.exp(rng.uniform(-2.0, 2.0, size=(episodes, 1)))
    x = np.zeros((episodes, steps))
    x[:, 0] = rng.normal(0, sd, episodes)
    for t in range(1, steps):
        x[:, t] = phi * x[:, t - 1] + rng.normal(0, sd * np.sqrt(1 - phi**2), episodes)
    return (level * np.exp(x)).ravel()


def test_bootstrap_tail_against_a_recorded_long_future():
    # Episodes recorded for 1,200 steps, labelled on the first 200: the truth comes from the
    # long future, the estimates see only the first 200 steps.
    rng = np.random.default_rng(0)
    E, long, T = 200, 1200, 200
    kl_long = ar1_kl(rng, E, long)
    truth = future_kl(kl_long, EpisodeLayout.from_lengths([long] * E), GAMMA).reshape(E, long)[:, :T]
    kl = kl_long.reshape(E, long)[:, :T].ravel()
    cut = EpisodeLayout.from_lengths([T] * E)
    zero = future_kl(kl, cut, GAMMA).reshape(E, T)
    C = tail_values(kl, cut.offset, cut.length, np.ones(E, bool), GAMMA, "bootstrap", None)
    boot = future_kl(kl, cut, GAMMA, C).reshape(E, T)
    last = slice(T - 100, T)
    mae_zero = np.abs(zero[:, last] - truth[:, last]).mean()
    mae_boot = np.abs(boot[:, last] - truth[:, last]).mean()
    assert mae_zero / mae_boot >= 5, (mae_zero, mae_boot)


def test_settings_are_checked_and_described():
    assert default_window(0.99) == 100 and default_window(0.9) == 10
    with pytest.raises(PplkitError, match="needs γ < 1"):
        check_tail("bootstrap", None, 1.0)
    check_tail("zero", None, 1.0)
    with pytest.raises(PplkitError, match="unknown --truncation-tail 'mean'"):
        check_tail("mean", None, 0.99)
    with pytest.raises(PplkitError, match="--tail-window 0 is below 1"):
        check_tail("bootstrap", 0, 0.99)
    with pytest.raises(PplkitError, match="only applies to --truncation-tail bootstrap"):
        check_tail("zero", 10, 0.99)
    assert describe("bootstrap", None, 0.99)["window"] == 100 and describe("zero", None, 0.99)["window"] is None
