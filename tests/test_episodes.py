"""The shared episode loop: episode order over envs, ends, hand-computed returns, and what act and on_step see."""

from __future__ import annotations

import gymnasium as gym
import numpy as np

from pplkit.episodes import run_episodes


class Counter(gym.Env):
    """obs = [episode, t]; reward = action; success from step ``success_at``; terminates after ``length`` steps."""

    observation_space = gym.spaces.Box(-np.inf, np.inf, (2,), np.float64)
    action_space = gym.spaces.Box(-10, 10, (1,), np.float64)

    def __init__(self, length: int, success_at: int | None = None, truncate: bool = False) -> None:
        self.length, self.success_at, self.truncate = length, success_at, truncate
        self.resets: list[int] = []

    def start(self, episode: int) -> np.ndarray:
        self.resets.append(episode)
        self.episode, self.t = episode, 0
        return np.array([episode, 0.0])

    def step(self, action):
        self.t += 1
        done = self.t >= self.length
        info = {"success": self.success_at is not None and self.t >= self.success_at}
        return (np.array([self.episode, self.t], float), float(action[0]), done and not self.truncate,
                done and self.truncate, info)


def test_episodes_run_round_robin_and_come_back_in_episode_order():
    envs = [Counter(3), Counter(5)]
    seen = []

    def act(obs, episodes):
        seen.append(episodes.tolist())
        assert np.array_equal(obs[:, 0], episodes)  # each row is the observation of the episode it is acting for
        return (episodes + 1.0)[:, None]  # reward per step = episode id + 1

    stats = run_episodes(envs, 5, act, lambda i, k: envs[i].start(k))
    # env 0 runs episodes 0, 2, 4 (3 steps each), env 1 runs 1, 3 (5 steps each)
    assert envs[0].resets == [0, 2, 4] and envs[1].resets == [1, 3]
    np.testing.assert_array_equal(stats.lengths, [3, 5, 3, 5, 3])
    np.testing.assert_array_equal(stats.returns, [3 * 1, 5 * 2, 3 * 3, 5 * 4, 3 * 5])
    assert not stats.successes.any()
    # lockstep: both envs act together until env 1 is the only one running
    assert seen[:3] == [[0, 1]] * 3 and seen[3] == [2, 1] and seen[-1] == [3]


def test_an_episode_ends_at_success_truncation_or_max_steps_and_on_step_sees_every_step():
    steps = []
    env = Counter(10, success_at=4)
    stats = run_episodes([env], 2, lambda obs, e: np.ones((len(obs), 1)), lambda i, k: env.start(k), stop_at_success=True,
                         on_step=lambda k, o, a, n, r, term, trunc, info: steps.append((k, int(o[1]), int(n[1]), r)))
    np.testing.assert_array_equal(stats.lengths, [4, 4])
    assert stats.successes.all() and stats.returns.tolist() == [4.0, 4.0]
    assert steps[:4] == [(0, 0, 1, 1.0), (0, 1, 2, 1.0), (0, 2, 3, 1.0), (0, 3, 4, 1.0)] and len(steps) == 8
    # without stop_at_success the episode runs on: success is any step's
    env = Counter(10, success_at=4)
    stats = run_episodes([env], 1, lambda obs, e: np.ones((1, 1)), lambda i, k: env.start(k))
    assert stats.lengths.tolist() == [10] and stats.successes.tolist() == [True]
    env = Counter(6, truncate=True)
    assert run_episodes([env], 1, lambda obs, e: np.ones((1, 1)), lambda i, k: env.start(k)).lengths.tolist() == [6]
    env = Counter(10**6)
    assert run_episodes([env], 2, lambda obs, e: np.ones((1, 1)), lambda i, k: env.start(k),
                        max_steps=7).lengths.tolist() == [7, 7]


def test_fewer_episodes_than_envs_uses_only_the_first_envs():
    envs = [Counter(2) for _ in range(4)]
    stats = run_episodes(envs, 2, lambda obs, e: np.zeros((len(obs), 1)), lambda i, k: envs[i].start(k))
    assert stats.lengths.tolist() == [2, 2] and [e.resets for e in envs] == [[0], [1], [], []]
