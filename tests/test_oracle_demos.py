"""Demonstrations for oracle training: the demo replay buffer, scripted demos, rollouts as demos."""

from __future__ import annotations

import json
import zipfile

import numpy as np
import pytest
import torch
from stable_baselines3 import SAC

from pplkit.envs import describe_env, make_env
from pplkit.errors import PplkitError
from pplkit.oracle.demos import Demos, collect_scripted_demos, demos_from_rollouts, parse_demos
from pplkit.oracle.replay import DemoReplayBuffer, install_demos
from pplkit.oracle.train import TrainConfig, read_run, train_oracle
from pplkit.storage.rollouts import write_rollouts
from tests.fixtures_rollouts import synthetic_rollouts

pytestmark = pytest.mark.slow  # Meta-World scripted demonstrations and training


def sentinel_demos(n: int, obs_dim: int = 3, act_dim: int = 1) -> Demos:
    """Demos whose rewards (1000 + row) tell their rows apart from online data."""
    return Demos(observations=np.zeros((n, obs_dim), np.float32), next_observations=np.zeros((n, obs_dim), np.float32),
                 actions=np.zeros((n, act_dim), np.float32), rewards=1000 + np.arange(n, dtype=np.float32),
                 dones=np.zeros(n, np.float32), episode_success=np.zeros(1, bool), episode_noise=np.zeros(1))


def pendulum_model(buffer_size: int = 10) -> SAC:
    return SAC("MlpPolicy", make_env("Pendulum-v1"), buffer_size=buffer_size, policy_kwargs={"net_arch": [8]}, seed=0,
               device="cpu")


def fill_online(buffer: DemoReplayBuffer, n: int) -> None:
    for i in range(n):
        buffer.add(np.zeros((1, 3)), np.zeros((1, 3)), np.zeros((1, 1)), np.array([-float(i)]), np.array([False]), [{}])


@pytest.mark.parametrize("share, want", [(0.5, 128), (0.25, 64), (0.0, 0)])
def test_each_batch_draws_its_share_from_the_demos(share, want):
    model = pendulum_model()
    buffer = install_demos(model, sentinel_demos(40), share)
    fill_online(buffer, 5)
    np.random.seed(0)
    for _ in range(20):
        batch = buffer.sample(256)
        assert batch.rewards.shape == (256, 1) and batch.observations.shape == (256, 3)
        assert int((batch.rewards >= 1000).sum()) == want  # exactly the share, every batch
        assert batch.dones.shape == (256, 1) and batch.next_observations.shape == (256, 3)


def test_demos_are_never_evicted_by_online_data():
    model = pendulum_model(buffer_size=10)
    buffer = install_demos(model, sentinel_demos(40), 0.5)
    fill_online(buffer, 500)  # the 10-slot ring buffer wraps 50 times
    assert buffer.full and buffer.n_demos() == 40
    np.random.seed(1)
    seen = set()
    online = set()
    for _ in range(50):
        r = buffer.sample(64).rewards.flatten().numpy()
        seen |= {int(v) - 1000 for v in r if v >= 1000}
        online |= {int(-v) for v in r if v < 1000}
    assert seen == set(range(40))  # every demo row is still drawn
    assert online == set(range(490, 500))  # the ring holds only the newest online steps


def test_an_empty_online_buffer_draws_only_demos():
    buffer = install_demos(pendulum_model(), sentinel_demos(5), 0.5)
    assert buffer.demo_rows(32) == 32 and bool((buffer.sample(32).rewards >= 1000).all())


def test_bad_share_is_refused():
    with pytest.raises(PplkitError, match="demo share"):
        install_demos(pendulum_model(), sentinel_demos(5), 1.0)


def test_parse_demos():
    assert parse_demos("scripted:12").episodes == 12 and parse_demos("scripted").episodes == 20
    assert parse_demos("runs/demos.h5").path == "runs/demos.h5"
    for bad in ("scripted:x", "scripted:0", ""):
        with pytest.raises(PplkitError):
            parse_demos(bad)


def test_scripted_demos_on_metaworld_are_clipped_seeded_and_succeed():
    desc = describe_env("drawer-open-v3", seed=3)
    a = collect_scripted_demos(desc, 2, (0.0, 0.3), seed=3)
    assert len(a) == 1000 and a.observations.shape == (1000, 39) and a.actions.shape == (1000, 4)
    assert np.abs(a.actions).max() <= 1.0  # the gain-50 expert's raw actions are clipped
    assert a.episode_success.tolist() == [True, True] and a.episode_noise.tolist() == [0.0, 0.3]
    assert not a.dones.any()  # Meta-World's 500-step end is a time limit, not a termination
    assert np.array_equal(a.next_observations[:-1][:499], a.observations[1:500])
    assert a.meta["episodes"] == 2 and a.meta["noise"] == [0.0, 0.3] and a.meta["success_rate"] == 1.0
    b = collect_scripted_demos(desc, 2, (0.0, 0.3), seed=3)
    assert np.array_equal(a.actions, b.actions) and np.array_equal(a.observations, b.observations)
    clean, noisy = a.actions[:500], a.actions[500:]
    assert np.mean(np.abs(noisy) == 1.0) < np.mean(np.abs(clean) == 1.0) + 0.5  # noise was added and clipped
    assert not np.array_equal(noisy, collect_scripted_demos(desc, 2, (0.0, 0.0), seed=3).actions[500:])


def test_no_scripted_policy_outside_metaworld():
    with pytest.raises(PplkitError, match="no scripted policy"):
        TrainConfig(env="Pendulum-v1", steps=100, demos="scripted:2")  # refused when built


def test_rollouts_file_as_demos_trains_and_is_recorded(tmp_path):
    path = tmp_path / "demos.h5"
    write_rollouts(path, synthetic_rollouts(lengths=(30, 20)))
    demos = demos_from_rollouts(path, describe_env("Pendulum-v1"))
    assert len(demos) == 50 and demos.meta["episodes"] == 2
    assert np.abs(demos.actions).max() <= 1.0  # Pendulum's ±2 actions in SB3's [−1, 1] units
    assert demos.dones.tolist() == [0.0] * 49 + [1.0]  # the last synthetic episode terminates
    out = tmp_path / "run"
    zoo = train_oracle(TrainConfig(env="Pendulum-v1", steps=300, net=(16,), learning_starts=0, eval_every=300,
                                   eval_episodes=1, confirm_episodes=1, checkpoint_every=300, milestones=(-5000.0,),
                                   demos=str(path), demo_share=0.25), out)
    assert zoo.meta["demos"]["episodes"] == 2 and zoo.meta["demos"]["share"] == 0.25
    assert zoo.meta["demos"]["sha256"] and read_run(out)["demos"]["steps"] == 50
    # checkpoints stay stock SAC zips: the demos are not saved into them
    with zipfile.ZipFile(out / zoo.oracle.path) as z:
        data = json.loads(z.read("data"))
    assert "replay_buffer_kwargs" not in json.dumps(data) or "demos" not in json.dumps(data["replay_buffer_kwargs"])
    assert "DemoReplayBuffer" not in json.dumps(data)
    with pytest.raises(PplkitError, match="holds Pendulum-v1 episodes"):
        demos_from_rollouts(path, describe_env("MountainCarContinuous-v0"))


def test_demo_samples_reach_the_gradient_step(monkeypatch):
    """SAC's train() draws its minibatches from the demo buffer (not a copy of SB3's own)."""
    model = pendulum_model(buffer_size=100)
    model.learning_starts = 0
    buffer = install_demos(model, sentinel_demos(20), 0.5)
    drawn: list[int] = []
    original = DemoReplayBuffer.sample

    def spy(self, batch_size, env=None):
        batch = original(self, batch_size, env)
        drawn.append(int((batch.rewards >= 1000).sum()))
        return batch

    monkeypatch.setattr(DemoReplayBuffer, "sample", spy)
    torch.manual_seed(0)
    model.learn(20)
    assert model.replay_buffer is buffer and drawn and all(d == 128 for d in drawn[1:])


def _demo_sac(demo_bc: float, demos: Demos, loss: str = "mse"):
    from pplkit.oracle.replay import DemoSAC

    model = DemoSAC("MlpPolicy", make_env("Pendulum-v1"), buffer_size=200, learning_starts=0, batch_size=32,
                    policy_kwargs={"net_arch": [16]}, seed=0, device="cpu")
    model.demo_bc = demo_bc
    model.demo_bc_loss = loss
    install_demos(model, demos, 0.5)
    return model


def test_demo_bc_pulls_the_actor_to_the_demo_actions_and_zero_is_plain_sac():
    torch.set_num_threads(1)
    rng = np.random.default_rng(0)
    obs = rng.normal(size=(64, 3)).astype(np.float32)
    demos = Demos(observations=obs, next_observations=obs, actions=np.full((64, 1), 0.8, np.float32),
                  rewards=np.zeros(64, np.float32), dones=np.zeros(64, np.float32),
                  episode_success=np.zeros(1, bool), episode_noise=np.zeros(1))

    def error(model) -> float:
        with torch.no_grad():
            return float(((model.actor(torch.as_tensor(obs), deterministic=True) - 0.8) ** 2).mean())

    plain, cloned = _demo_sac(0.0, demos), _demo_sac(0.4, demos)
    before = error(cloned)
    plain.learn(300)
    cloned.learn(300)
    # λ = E|Q| is small this early on Pendulum, so the pull is gentle, but it is there
    assert error(cloned) < 0.6 * before and error(cloned) < 0.8 * error(plain)
    # w = 0 is SB3's SAC step for step: same weights as a stock SAC with the same buffer and seed
    stock = SAC("MlpPolicy", make_env("Pendulum-v1"), buffer_size=200, learning_starts=0, batch_size=32,
                policy_kwargs={"net_arch": [16]}, seed=0, device="cpu")
    install_demos(stock, demos, 0.5)
    stock.learn(300)
    a, b = plain.policy.state_dict(), stock.policy.state_dict()
    assert all(torch.equal(a[k], b[k]) for k in a)


def _constant_demos(action: float, rows: int = 64) -> Demos:
    obs = np.random.default_rng(0).normal(size=(rows, 3)).astype(np.float32)
    return Demos(observations=obs, next_observations=obs, actions=np.full((rows, 1), action, np.float32),
                 rewards=np.zeros(rows, np.float32), dones=np.zeros(rows, np.float32),
                 episode_success=np.zeros(1, bool), episode_noise=np.zeros(1))


def test_nll_cloning_loss_is_the_squashed_gaussian_negative_log_likelihood():
    from pplkit.oracle.replay import NLL_ACTION_LIMIT

    torch.set_num_threads(1)
    model = _demo_sac(0.4, _constant_demos(1.0), loss="nll")
    obs = torch.as_tensor(np.random.default_rng(1).normal(size=(5, 3)), dtype=torch.float32)
    act = torch.tensor([[1.0], [-1.0], [0.3], [0.0], [-0.5]])
    with torch.no_grad():
        got = model._bc_loss(obs, act).numpy()
        mean, log_std, _ = model.actor.get_action_dist_params(obs)
    mu, sigma = mean.numpy()[:, 0].astype(np.float64), np.exp(log_std.numpy()[:, 0].astype(np.float64))
    a = np.clip(act.numpy()[:, 0].astype(np.float64), -NLL_ACTION_LIMIT, NLL_ACTION_LIMIT)  # ±1 pulled inside
    u = np.arctanh(a)
    # log N(u; μ, σ) − log(1 − a² + 1e-6): SB3's squashed-Gaussian density (its ε in the Jacobian)
    want = -(-0.5 * ((u - mu) / sigma) ** 2 - np.log(sigma) - 0.5 * np.log(2 * np.pi) - np.log(1 - a ** 2 + 1e-6))
    np.testing.assert_allclose(got, want, rtol=2e-4, atol=2e-4)
    model.demo_bc_loss = "mse+nll"  # the sum, the squared error on tanh μ added
    with torch.no_grad():
        both = model._bc_loss(obs, act).numpy()
    np.testing.assert_allclose(both, want + (np.tanh(mu) - act.numpy()[:, 0]) ** 2, rtol=2e-4, atol=2e-4)


def test_nll_cloning_shrinks_sigma_at_the_demos_where_mse_leaves_it():
    torch.set_num_threads(1)
    demos = _constant_demos(0.5)
    obs = torch.as_tensor(demos.observations)

    def sigma(model) -> float:
        with torch.no_grad():
            return float(model.actor.get_action_dist_params(obs)[1].exp().mean())

    # λ = E|Q| is small this early on Pendulum: a large weight makes the pull visible in 300 steps
    mse, nll = _demo_sac(10.0, demos, "mse"), _demo_sac(10.0, demos, "nll")
    before = sigma(nll)
    mse.learn(300)
    nll.learn(300)
    print(f"sigma before {before:.3f}, after mse {sigma(mse):.3f}, after nll {sigma(nll):.3f}")
    assert sigma(nll) < 0.5 * before and sigma(nll) < 0.5 * sigma(mse)


def test_unknown_cloning_loss_is_refused():
    from pplkit.errors import PplkitError
    from pplkit.oracle.train import TrainConfig

    with pytest.raises(PplkitError, match="demo-bc-loss must be one of mse, nll, mse\\+nll"):
        TrainConfig(env="Pendulum-v1", steps=10, demos="x.h5", demo_bc=0.4, demo_bc_loss="l1")


def _halving_expert(obs: np.ndarray) -> np.ndarray:
    """A stand-in expert whose label is easy to check: half the first observation entry."""
    return np.array([0.5 * float(obs[0])], dtype=np.float32)


def test_expert_labels_every_online_step_and_relabels_a_restored_buffer():
    model = pendulum_model(buffer_size=10)
    buffer = install_demos(model, sentinel_demos(5), 0.5)
    for i in range(3):  # stored before the expert came: a resumed run's rows
        buffer.add(np.full((1, 3), float(i)), np.zeros((1, 3)), np.zeros((1, 1)), np.zeros(1), np.array([False]), [{}])
    buffer.set_expert(_halving_expert)
    for i in range(3, 14):  # and after it: the 10-slot ring wraps, the labels with it
        buffer.add(np.full((1, 3), float(i)), np.zeros((1, 3)), np.zeros((1, 1)), np.zeros(1), np.array([False]), [{}])
    assert buffer.expert_actions is not None
    np.testing.assert_array_equal(buffer.expert_actions[:, 0, 0], 0.5 * buffer.observations[:, 0, 0])
    assert sorted(buffer.observations[:, 0, 0].tolist()) == [float(i) for i in range(4, 14)]
    np.random.seed(0)
    obs, act = buffer.sample_expert_labels(200)
    assert obs.shape == (200, 3) and act.shape == (200, 1) and obs.dtype == torch.float32
    torch.testing.assert_close(act[:, 0], 0.5 * obs[:, 0])
    assert set(obs[:, 0].tolist()) == {float(i) for i in range(4, 14)}  # only what the ring holds


def test_expert_labels_reach_the_cloning_step(monkeypatch):
    """With an expert the cloning step's batch is the demo rows plus as many labelled online rows."""
    from pplkit.oracle.replay import DemoSAC

    model = _demo_sac(0.4, _constant_demos(0.5, rows=64))
    model.replay_buffer.set_expert(_halving_expert)
    seen: list[tuple[int, float]] = []
    original = DemoSAC._bc_loss

    def spy(self, obs, act):
        seen.append((len(obs), float((act[len(act) // 2:, 0] - 0.5 * obs[len(obs) // 2:, 0]).abs().max())))
        return original(self, obs, act)

    monkeypatch.setattr(DemoSAC, "_bc_loss", spy)
    torch.set_num_threads(1)
    model.learn(40)
    assert seen and all(n == 32 for n, _ in seen)  # 16 demo rows (share 0.5 of 32) + 16 online rows
    assert all(err < 1e-6 for _, err in seen)  # the second half carries the expert's labels


def test_expert_labels_with_the_scripted_expert_train_and_are_recorded(tmp_path):
    config = TrainConfig(env="drawer-open-v3", steps=300, seed=0, eval_every=300, eval_episodes=1, confirm_episodes=1,
                         heldout_episodes=1,
                         checkpoint_every=300, learning_starts=100, demos="scripted:1", demo_bc=0.4,
                         expert_labels=True, net=(32, 32))
    from pplkit.oracle.card import card_text

    train_oracle(config, tmp_path / "run")
    run = read_run(tmp_path / "run")
    assert run["config"]["expert_labels"] is True
    assert "every online step also labelled with the scripted expert's action" in card_text(tmp_path / "run")


@pytest.mark.parametrize("kwargs", [dict(demos="scripted:2"), dict(demo_bc=0.4, demos="x.h5"), dict()])
def test_expert_labels_need_a_scripted_expert_and_a_cloning_weight(kwargs):
    with pytest.raises(PplkitError, match="expert-labels needs a scripted expert and a cloning weight"):
        TrainConfig(env="drawer-open-v3", steps=10, expert_labels=True, **kwargs)


def test_a_resumed_run_labels_its_restored_buffer_again(tmp_path, monkeypatch):
    """The labels are not saved with the buffer: a resume labels every restored online row again."""
    cfg = dict(env="drawer-open-v3", seed=0, eval_every=200, eval_episodes=1, confirm_episodes=1, checkpoint_every=200,
               learning_starts=50, demos="scripted:1", demo_bc=0.4, expert_labels=True, net=(16, 16), milestones=(1.0,),
               early_stop=False)
    train_oracle(TrainConfig(steps=200, **cfg), tmp_path / "run")
    labelled: list[tuple[int, bool]] = []
    original = DemoReplayBuffer.set_expert

    def spy(self, expert):
        original(self, expert)
        n = self.size()
        want = np.stack([expert(self.observations[i, 0]) for i in range(n)])
        labelled.append((n, bool(np.array_equal(self.expert_actions[:n, 0], want))))

    monkeypatch.setattr(DemoReplayBuffer, "set_expert", spy)
    train_oracle(None, tmp_path / "run", resume=True, steps=300)
    assert labelled == [(200, True)]  # the 200 restored steps, each with the scripted expert's action
