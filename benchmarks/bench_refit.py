"""Benchmark ``pplkit oracle refit``'s critic update against SB3's own, side by side in one run.

The reference is the critic half of ``stable_baselines3.SAC.train`` run on a real SB3 SAC:
its own ``replay_buffer.sample``, ``actor.action_log_prob`` of s', the min of the target
critics minus α log π, the ½ Σ MSE critic loss, ``critic.optimizer`` step and
``polyak_update`` — the lines of ``train()`` verbatim, without the actor and entropy-coefficient
losses and steps, which a refit leaves out (actor and α frozen). That is the work a refit
step must do, so "as fast as SB3" means as fast as this. SB3's whole ``train()`` (actor and
α steps included) is timed too, for scale.

pplkit's side is :func:`pplkit.oracle.critic_fit.fit_critic` on a copy of the same model
(same networks, batch size, transitions: its rollouts and online pools hold the transitions
of SB3's buffer, half of each batch from each). The variants alternate in chunks of
``--chunk`` steps (one round: each variant one chunk, the order reversed every other round),
so other processes' load on this shared machine hits them alike; wall and process CPU seconds
are kept per variant and round. The ratio is the median over rounds of the reference's time
over refit's (a load spike in one chunk moves one round, not the result). Bar: refit's rate
≥ 0.9× the reference's, on the worse of the wall and CPU medians.

Run: ``python -m benchmarks.bench_refit [--steps 4000] [--chunk 500] [--task drawer-open-v3] [--quick]``
"""

from __future__ import annotations

import argparse
import copy
import time

import numpy as np

BAR = 0.9


def _model(task: str, net: tuple[int, ...], batch: int, transitions: int, seed: int):
    """An SB3 SAC on ``task`` whose replay buffer holds ``transitions`` random ones (uniform actions, random rewards)."""
    from stable_baselines3 import SAC

    from pplkit.envs import describe_env, make_env

    env = make_env(describe_env(task, seed=seed))
    model = SAC("MlpPolicy", env, buffer_size=transitions, batch_size=batch, policy_kwargs={"net_arch": list(net)},
                seed=seed, device="cpu", verbose=0)
    rng = np.random.default_rng(seed)
    obs_dim, act_dim = env.observation_space.shape[0], env.action_space.shape[0]
    buf = model.replay_buffer
    buf.observations[:, 0] = rng.standard_normal((transitions, obs_dim)).astype(np.float32)
    buf.next_observations[:, 0] = buf.observations[:, 0] + 0.01 * rng.standard_normal((transitions, obs_dim)).astype(np.float32)
    buf.actions[:, 0] = rng.uniform(-1, 1, (transitions, act_dim)).astype(np.float32)
    buf.rewards[:, 0] = rng.uniform(0, 10, transitions).astype(np.float32)
    buf.dones[:, 0] = 0.0
    buf.timeouts[:, 0] = 0.0
    buf.full, buf.pos = True, 0
    from stable_baselines3.common.logger import Logger

    model.set_logger(Logger(folder=None, output_formats=[]))
    env.close()
    return model


def sb3_critic_steps(model, steps: int) -> None:
    """The critic half of SB3's ``SAC.train`` (see the module doc), ``steps`` gradient steps."""
    import torch as th
    import torch.nn.functional as F
    from stable_baselines3.common.utils import polyak_update

    model.policy.set_training_mode(True)
    for gradient_step in range(steps):
        replay_data = model.replay_buffer.sample(model.batch_size, env=model._vec_normalize_env)
        discounts = replay_data.discounts if replay_data.discounts is not None else model.gamma
        ent_coef = th.exp(model.log_ent_coef.detach())
        with th.no_grad():
            next_actions, next_log_prob = model.actor.action_log_prob(replay_data.next_observations)
            next_q_values = th.cat(model.critic_target(replay_data.next_observations, next_actions), dim=1)
            next_q_values, _ = th.min(next_q_values, dim=1, keepdim=True)
            next_q_values = next_q_values - ent_coef * next_log_prob.reshape(-1, 1)
            target_q_values = replay_data.rewards + (1 - replay_data.dones) * discounts * next_q_values
        current_q_values = model.critic(replay_data.observations, replay_data.actions)
        critic_loss = 0.5 * sum(F.mse_loss(current_q, target_q_values) for current_q in current_q_values)
        critic_loss.item()
        model.critic.optimizer.zero_grad()
        critic_loss.backward()
        model.critic.optimizer.step()
        if gradient_step % model.target_update_interval == 0:
            polyak_update(model.critic.parameters(), model.critic_target.parameters(), model.tau)
            polyak_update(model.batch_norm_stats, model.batch_norm_stats_target, 1.0)


def main() -> None:
    import torch
    from rich.console import Console
    from rich.table import Table

    from pplkit.oracle.critic_fit import CriticFit, fit_critic
    from pplkit.oracle.transitions import Transitions

    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--task", default="drawer-open-v3")
    parser.add_argument("--steps", type=int, default=4000, help="gradient steps per variant")
    parser.add_argument("--chunk", type=int, default=500, help="steps per alternation")
    parser.add_argument("--net", default="256,256")
    parser.add_argument("--batch", type=int, default=256)
    parser.add_argument("--transitions", type=int, default=50_000)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--quick", action="store_true", help="1,000 steps in chunks of 250")
    args = parser.parse_args()
    if args.quick:
        args.steps, args.chunk = 1000, 250
    torch.set_num_threads(args.threads)
    net = tuple(int(v) for v in args.net.split(","))
    sb3 = _model(args.task, net, args.batch, args.transitions, args.seed)
    full = copy.deepcopy(sb3)
    ours = copy.deepcopy(sb3)
    buf = sb3.replay_buffer
    half = args.transitions // 2
    rows = lambda lo, hi: Transitions(  # noqa: E731
        observations=buf.observations[lo:hi, 0].copy(), actions=buf.actions[lo:hi, 0].copy(),
        rewards=buf.rewards[lo:hi, 0].copy(), next_observations=buf.next_observations[lo:hi, 0].copy(),
        dones=buf.dones[lo:hi, 0].copy(), episodes=1)
    pool_r, pool_o = rows(0, half), rows(half, args.transitions)
    times: dict[str, list[tuple[float, float]]] = {name: [] for name in ("sb3 critic", "pplkit refit", "sb3 train")}
    steps = args.steps - args.steps % args.chunk
    variants = {
        "sb3 critic": lambda k: sb3_critic_steps(sb3, args.chunk),
        "pplkit refit": lambda k: fit_critic(ours, pool_r, pool_o, CriticFit(
            steps=args.chunk, batch_size=args.batch, online_share=0.5, lr=3e-4, gamma=0.99, tau=0.005, seed=args.seed + k + 1)),
        "sb3 train": lambda k: full.train(gradient_steps=args.chunk, batch_size=args.batch),
    }
    for name, run in variants.items():  # warm-up: first calls allocate
        run(-1) if name != "sb3 train" else full.train(gradient_steps=20, batch_size=args.batch)
    for k in range(steps // args.chunk):
        order = list(variants) if k % 2 == 0 else list(variants)[::-1]
        for name in order:
            t, cpu = time.perf_counter(), time.process_time()
            variants[name](k)
            times[name].append((time.perf_counter() - t, time.process_time() - cpu))
    table = Table(title=f"critic update on {args.task} shapes: SAC {args.net}, batch {args.batch}, {steps} steps each, "
                        f"{args.threads} thread(s), {steps // args.chunk} rounds of {args.chunk}-step chunks")
    for col in ("variant", "wall s", "steps/s", "CPU s", "vs sb3 critic, median of rounds (wall / CPU)"):
        table.add_column(col)
    ref = np.array(times["sb3 critic"])
    medians = {}
    for name, rows in times.items():
        arr = np.array(rows)
        wall, cpu = arr.sum(axis=0)
        medians[name] = np.median(ref / arr, axis=0)
        table.add_row(name, f"{wall:.1f}", f"{steps / wall:.0f}", f"{cpu:.1f}",
                      f"{medians[name][0]:.2f}× / {medians[name][1]:.2f}×")
    console = Console()
    console.print(table)
    ratio = float(min(medians["pplkit refit"]))
    verdict = "meets" if ratio >= BAR else "MISSES"
    console.print(f"pplkit refit runs {ratio:.2f}× SB3's critic update (worse of the wall and CPU medians): {verdict} "
                  f"the bar (≥ {BAR}×). The reference is train()'s critic half; the whole train() is shown for scale.")


if __name__ == "__main__":
    main()
