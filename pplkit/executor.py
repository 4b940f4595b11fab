"""How a stage runs its independent units: one small executor interface, and a local executor.

A :class:`Unit` is one function call whose result goes back to the driver (the process that
runs the stage): a chunk of a recording returns its episodes' arrays, a chunk of the critic
pass its per-step values, an oracle training its run folder's files. The driver writes every
file itself with the usual atomic writers, so a stage gives the same files whichever executor
ran its units. The stages decide what a unit is (:func:`pplkit.record.record_rollouts`,
:func:`pplkit.label.critic_pass.estimate_steps`, :func:`pplkit.build.build`); this module only runs them.

* :class:`LocalExecutor` runs units one after another in this process.
* :class:`ProcessExecutor` runs them in local worker processes (``pplkit audit --processes``).
* :class:`pplkit.build.ray_executor.RayExecutor` submits them as Ray tasks (``pplkit build
  --ray``); the stages see only this interface, so none of them imports Ray.

Large read-only inputs (loaded policies, the oracle, the rollouts) reach the units once
through :meth:`Executor.share` (Ray's object store), not once per unit.
"""

from __future__ import annotations

import abc
import contextlib
import dataclasses
import threading
from collections.abc import Callable, Iterator, Sequence
from typing import Any

OnResult = Callable[[int, Any], None]


@dataclasses.dataclass(frozen=True)
class Unit:
    """One call ``fn(*args)`` and what it occupies while it runs (``cpus``, ``gpus``).

    ``fn`` must be a module-level function (workers import it); ``args`` may hold handles
    from :meth:`Executor.share`. ``name`` appears in progress and error messages.
    """

    name: str
    fn: Callable[..., Any]
    args: tuple[Any, ...] = ()
    cpus: float = 1.0
    gpus: float = 0.0


class Cancelled(Exception):
    """Raised in a driver thread whose units were cancelled because another unit failed."""


class Executor(abc.ABC):
    """Runs units and hands each result to the driver as it arrives.

    ``parallelism`` is how many units can run at once; stages cut their work into about
    twice as many units (:func:`unit_count`). ``in_process``: units run in this process
    (then the driver calls :meth:`run` from one thread; torch's thread count is global).
    Otherwise several driver threads (one per recipe) may use the executor, each inside
    :meth:`driving`: one thread at a time runs pplkit code (gymnasium's registry, h5py and
    torch settings are not made for threads), and a thread waiting for its units lets the
    others run. :meth:`stop` makes every :meth:`run` call raise :class:`Cancelled`.
    """

    parallelism: int = 1
    in_process: bool = True

    def __init__(self) -> None:
        self._stopped = threading.Event()
        self._driver = threading.Lock()
        self._local = threading.local()

    @contextlib.contextmanager
    def driving(self) -> Iterator[None]:
        """Run the enclosed driver code as the one driver thread (released while waiting for units)."""
        with self._driver:
            self._local.driving = True
            try:
                yield
            finally:
                self._local.driving = False

    @contextlib.contextmanager
    def waiting(self) -> Iterator[None]:
        """Let the other driver threads run while this one waits (no pplkit code inside)."""
        if not getattr(self._local, "driving", False):
            yield
            return
        self._local.driving = False
        self._driver.release()
        try:
            yield
        finally:
            self._driver.acquire()
            self._local.driving = True

    def share(self, value: Any) -> Any:
        """A handle to pass ``value`` to many units (the value itself here)."""
        return value

    @abc.abstractmethod
    def run(self, units: Sequence[Unit], on_result: OnResult | None = None) -> list[Any]:
        """Run ``units``; call ``on_result(i, result)`` in this thread as unit ``i`` finishes; results in order."""

    def stop(self) -> None:
        """Stop the build: running :meth:`run` calls (and new ones) raise :class:`Cancelled`."""
        self._stopped.set()

    def clear_stop(self) -> None:
        """Accept units again (the next build)."""
        self._stopped.clear()

    @property
    def stopped(self) -> bool:
        """Whether :meth:`stop` was called."""
        return self._stopped.is_set()

    def close(self) -> None:
        """Release what the executor started."""

    def __enter__(self) -> Executor:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()


class LocalExecutor(Executor):
    """Units one after another in this process.

    ``parallelism`` only tells the stages how finely to cut their work, so this executor
    can check that any cut gives the same files as the plain path.
    """

    def __init__(self, parallelism: int = 1) -> None:
        super().__init__()
        self.parallelism = max(1, int(parallelism))

    def run(self, units: Sequence[Unit], on_result: OnResult | None = None) -> list[Any]:
        results = []
        for i, unit in enumerate(units):
            if self.stopped:
                raise Cancelled()
            results.append(unit.fn(*unit.args))
            if on_result is not None:
                on_result(i, results[-1])
        return results


def _init_worker() -> None:
    # Ctrl-C goes to the driver, which stops the workers itself (no traceback from each of them);
    # one BLAS/torch thread per worker: the workers are the parallelism.
    import os
    import signal

    signal.signal(signal.SIGINT, signal.SIG_IGN)
    os.environ.setdefault("OMP_NUM_THREADS", "1")


class ProcessExecutor(Executor):
    """Units in ``processes`` fresh local worker processes (spawn), results handed back as they finish.

    The driver calls :meth:`run` from one thread. A few units are in flight per worker; on
    any error (Ctrl-C included) the workers are stopped at once instead of finishing theirs.
    """

    def __init__(self, processes: int) -> None:
        super().__init__()
        self.parallelism = max(1, int(processes))
        self.in_process = False

    def run(self, units: Sequence[Unit], on_result: OnResult | None = None) -> list[Any]:
        import concurrent.futures
        import multiprocessing
        from concurrent.futures.process import BrokenProcessPool

        from pplkit.errors import PplkitError

        results: list[Any] = [None] * len(units)
        if not units:
            return results
        pool = concurrent.futures.ProcessPoolExecutor(max_workers=min(self.parallelism, len(units)),
                                                      mp_context=multiprocessing.get_context("spawn"),
                                                      initializer=_init_worker)
        try:
            pending: dict[Any, int] = {}
            queue = list(range(len(units)))
            while queue or pending:
                if self.stopped:
                    raise Cancelled()
                while queue and len(pending) < 2 * self.parallelism:
                    i = queue.pop(0)
                    pending[pool.submit(units[i].fn, *units[i].args)] = i
                finished, _ = concurrent.futures.wait(pending, return_when=concurrent.futures.FIRST_COMPLETED)
                for future in finished:
                    i = pending.pop(future)
                    try:
                        results[i] = future.result()
                    except BrokenProcessPool as exc:
                        raise PplkitError(f"a worker process died running {units[i].name} (out of memory?)",
                                          "rerun with --resume to continue, with fewer --processes") from exc
                    if on_result is not None:
                        on_result(i, results[i])
        except BaseException:
            kill_pool(pool)
            raise
        pool.shutdown(wait=True)
        return results


def kill_pool(pool: Any) -> None:
    """Stop a ``ProcessPoolExecutor`` now: pending work cancelled, its workers terminated (not waited for)."""
    workers = list(getattr(pool, "_processes", {}).values())  # the pool offers no public kill
    pool.shutdown(wait=False, cancel_futures=True)
    for p in workers:
        with contextlib.suppress(Exception):
            p.terminate()


def unit_count(executor: Executor, n_jobs: int = 1) -> int:
    """Units to cut one piece of work into, when ``n_jobs`` such pieces run side by side (≥ 1)."""
    return max(1, -(-2 * executor.parallelism // max(1, n_jobs)))
