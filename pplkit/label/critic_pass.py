"""The per-step critic passes of a labelling run, in this process or as executor units.

:func:`estimate_steps` runs the value pass and the KL pass at the steps the score models
need. With an executor (:mod:`pplkit.executor`; Ray under ``pplkit build --ray``) each pass is
cut into chunks of whole batches (:func:`critic_chunks`): every batch, and hence every float,
is the one of the pass in one process.
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np
import torch

from pplkit.actions import ActionScaler
from pplkit.executor import Executor, Unit, unit_count
from pplkit.label.critic import (
    CriticConfig,
    PassStats,
    ProgressFn,
    StepEstimates,
    evaluate_kl_pair,
    evaluate_values,
    kl_batch_states,
    value_batch_states,
)
from pplkit.threads import compute_threads


def estimate_steps(
    model: Any, alpha: float, rollouts: Any, value_steps: np.ndarray | None, kl_steps: np.ndarray | None,
    config: CriticConfig, progress: ProgressFn | None = None, executor: Executor | None = None,
    noise_keys: np.ndarray | None = None,
) -> StepEstimates:
    """Run the per-step passes: values at the ``value_steps (T,) bool`` mask, KL at ``kl_steps``.

    With ``executor`` each pass runs as its units, chunks of whole batches
    (:func:`critic_chunks`): the same numbers. ``noise_keys (T,) int64``: the step ids that key
    the random draws (:class:`StepNoise`; ``None``: the rows themselves); not with ``executor``.
    """
    if executor is not None and noise_keys is not None:
        raise ValueError("noise_keys are not passed to executor units")
    T = rollouts.n_steps
    zeros = lambda: np.zeros(T, dtype=np.float64)  # noqa: E731
    est = StepEstimates(zeros(), zeros(), zeros(), zeros(), zeros(), zeros(), np.zeros(T, bool), np.zeros(T, bool), PassStats())
    scaler = ActionScaler(rollouts.action_space)
    shared = None if executor is None else (executor.share(model), executor.share(rollouts))  # once for both passes
    if value_steps is not None and value_steps.any():
        rows = np.nonzero(value_steps)[0]
        t0 = time.perf_counter()
        unit_actions = scaler.scale(rollouts.actions)
        if executor is None:
            q, v, v_var, vs, vs_var = evaluate_values(model, alpha, rollouts.observations, unit_actions, rows, config, progress,
                                                      noise_keys=noise_keys)
        else:
            assert shared is not None  # built above whenever an executor is given
            q, v, v_var, vs, vs_var = _values_on(executor, shared, alpha, unit_actions, rows, config, progress)
        for name, values in (("q", q), ("v", v), ("v_var", v_var), ("v_soft", vs), ("v_soft_var", vs_var)):
            getattr(est, name)[rows] = values
        est.has_value[rows] = True
        est.stats.value_states = len(rows)
        est.stats.critic_pairs = len(rows) * (config.value_samples + 1)
        est.stats.critic_seconds = time.perf_counter() - t0
    if kl_steps is not None and kl_steps.any():
        rows = np.nonzero(kl_steps)[0]
        t0 = time.perf_counter()
        if executor is None:
            pair = evaluate_kl_pair(model, rollouts, rows, config, noise_keys=noise_keys)
        else:
            assert shared is not None  # built above whenever an executor is given
            pair = _kl_on(executor, shared, rows, config)
        est.kl[rows] = pair[0]
        est.has_kl[rows] = True
        est.stats.kl_states = len(rows)
        if config.kl_log_std_min is not None:
            est.kl_unbounded, est.kl_clamped = zeros(), np.zeros(T, bool)
            est.kl_unbounded[rows] = pair[1]
            est.kl_clamped[rows] = pair[2] > 0
            est.stats.kl_clamped_states = int(np.count_nonzero(pair[2]))
        est.stats.kl_seconds = time.perf_counter() - t0
    return est





def critic_chunks(n: int, per_batch: int, units: int) -> list[tuple[int, int]]:
    """Row ranges ``[lo, hi)`` cutting ``n`` rows into about ``units`` runs of whole batches.

    Each chunk starts on a batch boundary of the whole pass, so the batches that
    :func:`evaluate_values` / :func:`evaluate_kl` form inside a chunk are exactly the whole
    pass's batches, and their floats (which depend on a batch's make-up) are the same.
    """
    batches = -(-n // per_batch)
    size = per_batch * -(-batches // max(1, units))
    return [(lo, min(n, lo + size)) for lo in range(0, n, size)]


def values_unit(threads: int, model: Any, alpha: float, rollouts: Any, unit_actions: np.ndarray, steps: np.ndarray,
                config: CriticConfig) -> np.ndarray:
    """:func:`evaluate_values` at ``steps`` as one (5, n) array, on ``threads`` torch threads (one unit)."""
    with compute_threads(threads):
        return np.stack(evaluate_values(model, alpha, rollouts.observations, unit_actions, steps, config))


def kl_unit(threads: int, model: Any, rollouts: Any, steps: np.ndarray, config: CriticConfig) -> np.ndarray:
    """:func:`evaluate_kl_pair` at ``steps``, (3, n), on ``threads`` torch threads (one unit)."""
    with compute_threads(threads):
        return evaluate_kl_pair(model, rollouts, steps, config)


def _values_on(executor: Executor, shared: tuple[Any, Any], alpha: float, unit_actions: np.ndarray, rows: np.ndarray,
               config: CriticConfig, progress: ProgressFn | None) -> np.ndarray:
    """The value pass at ``rows`` as units of ``executor``: (5, n), the numbers of :func:`evaluate_values`.

    ``shared`` = the shared (model, rollouts). Units use this process's torch thread count
    (and occupy that many CPUs): a matrix product's rounding can depend on it.
    """
    threads = torch.get_num_threads()
    chunks = critic_chunks(len(rows), value_batch_states(config), unit_count(executor))
    model, rollouts = shared
    args = (model, float(alpha), rollouts, executor.share(unit_actions))
    units = [Unit(f"critic values of steps {lo}-{hi - 1} of {len(rows)}", values_unit, (threads, *args, rows[lo:hi], config),
                  cpus=threads) for lo, hi in chunks]
    out = np.zeros((5, len(rows)), dtype=np.float64)
    done = [0]

    def keep(i: int, values: np.ndarray) -> None:
        lo, hi = chunks[i]
        out[:, lo:hi] = values
        done[0] += hi - lo
        if progress is not None:
            progress(done[0], len(rows))

    executor.run(units, on_result=keep)
    return out


def _kl_on(executor: Executor, shared: tuple[Any, Any], rows: np.ndarray, config: CriticConfig) -> np.ndarray:
    """The KL pass at ``rows`` as units of ``executor``: (3, n), the numbers of :func:`evaluate_kl_pair`."""
    threads = torch.get_num_threads()
    chunks = critic_chunks(len(rows), kl_batch_states(config), unit_count(executor))
    units = [Unit(f"critic KL of steps {lo}-{hi - 1} of {len(rows)}", kl_unit, (threads, *shared, rows[lo:hi], config),
                  cpus=threads) for lo, hi in chunks]
    return np.concatenate(executor.run(units), axis=1) if units else np.zeros((3, 0), dtype=np.float64)
