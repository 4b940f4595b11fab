"""Run a build's units as Ray tasks: :class:`RayExecutor`, the :class:`~pplkit.executor.Executor` of ``pplkit build --ray``.

:class:`RayExecutor` submits units as Ray tasks with their CPU and GPU needs. Ray retries a
unit whose worker died (``max_retries``) or that raised a transient error
(``retry_exceptions``: :data:`TRANSIENT_ERRORS`); a unit that still fails is raised as
:class:`~pplkit.errors.PplkitError`, the units of that call not yet finished are cancelled,
and the finished ones were already handed to the driver. :func:`pplkit.build.build_many`
then stops the other recipes' calls (:meth:`~pplkit.executor.Executor.stop`).

Ray is an optional extra (``pip install 'pplkit[ray]'``), imported only here; the stages
see only the executor interface of :mod:`pplkit.executor`.
"""

from __future__ import annotations

import logging
import os
import re
import socket
from collections.abc import Callable, Sequence
from typing import Any

from pplkit.errors import PplkitError
from pplkit.executor import Cancelled, Executor, OnResult, Unit

LOCAL = "local"
# What an address may be: local, auto, host:port, [v6]:port, or ray://… (Ray Client).
_ADDRESS = re.compile(r"^(local|auto|ray://\S+|[A-Za-z0-9_.\-]+:\d+|\[[0-9A-Fa-f:.]+\]:\d+)$")
# Errors of a worker's own I/O (temp files, a network filesystem) that may pass on a retry;
# anything else a unit raises is deterministic and fails at once.
TRANSIENT_ERRORS: tuple[type[BaseException], ...] = (OSError,)
DEFAULT_MAX_RETRIES = 3
POLL_S = 0.25  # how often a waiting driver thread checks whether another one stopped the build
PROBE_TIMEOUT_S = 5.0


def check_address(address: str) -> None:
    """Refuse an address that is none of ``local``, ``auto``, ``host:port`` or ``ray://host:port``."""
    if not _ADDRESS.match(address):
        raise PplkitError(f"--ray {address!r} is not a Ray address",
                          "use local (a Ray instance here), auto, host:6379 or ray://host:10001")


def import_ray() -> Any:
    """The ``ray`` module, or :class:`PplkitError` saying how to install it."""
    try:
        import ray
    except ImportError as exc:
        raise PplkitError("--ray needs Ray, which is not installed", "install pplkit[ray] (pip install 'pplkit[ray]')") from exc
    return ray


def local_only_environment() -> None:
    """Settings for a Ray instance of this machine alone, before ``ray`` is imported.

    No usage statistics are sent, and every Ray process listens and connects on 127.0.0.1
    only (Ray's single-machine mode, its default on macOS and Windows; otherwise it uses
    the address of the network interface).
    """
    os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
    os.environ.setdefault("RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER", "0")


def _probe(address: str, timeout_s: float = PROBE_TIMEOUT_S) -> None:
    """Fail fast where nothing listens at a ``host:port`` address (``ray.init`` retries for minutes)."""
    host, _, port = address.rpartition(":")
    if "://" in address or not host or not port.isdigit():
        return  # local, auto, ray://…: Ray finds out itself
    try:
        with socket.create_connection((host, int(port)), timeout=timeout_s):
            pass
    except OSError as exc:
        raise PplkitError(f"no Ray cluster answers at {address} ({exc.strerror or exc})",
                          "start one with `ray start --head` (docs/RAY.md), or fix the --ray address") from exc


def _call(fn: Callable[..., Any], *args: Any) -> Any:
    """The one Ray task: run a unit's function on the worker (Ray resolves shared handles in ``args``)."""
    return fn(*args)


class RayExecutor(Executor):
    """Units as Ray tasks on a cluster, or on a Ray instance started here.

    ``address``: a cluster (``ray://host:10001``, ``host:6379``, ``auto``), or ``local`` to start
    a Ray instance in this process with ``num_cpus`` CPUs (default all) that only listens
    on 127.0.0.1 and has no dashboard. ``auto`` is Ray's own: ``$RAY_ADDRESS`` if set, else the
    cluster this machine joined with ``ray start``. If Ray is already initialised in this process, that instance is used as it
    is (and left running by :meth:`close`).
    """

    def __init__(self, address: str = LOCAL, *, num_cpus: int | None = None,
                 max_retries: int = DEFAULT_MAX_RETRIES) -> None:
        super().__init__()
        check_address(address)
        self.address = address
        if self.address == LOCAL:
            local_only_environment()
        ray = import_ray()
        _probe(self.address)
        self._ray = ray
        self.max_retries = int(max_retries)
        self._owned = False
        if not ray.is_initialized():
            try:
                if self.address == LOCAL:
                    ray.init(address=LOCAL, num_cpus=num_cpus, include_dashboard=False, _node_ip_address="127.0.0.1",
                             log_to_driver=False, logging_level=logging.WARNING)
                else:
                    ray.init(address=self.address, log_to_driver=False, logging_level=logging.WARNING)
            except (ConnectionError, RuntimeError, ValueError) as exc:
                raise PplkitError(
                    f"cannot connect to the Ray cluster at {self.address} ({_first_line(exc)})",
                    "start one with `ray start --head` (docs/RAY.md), or fix the --ray address",
                ) from exc
            self._owned = True
        self.parallelism = max(1, int(ray.cluster_resources().get("CPU", 1)))
        self.in_process = False
        self._task = ray.remote(_call)

    def share(self, value: Any) -> Any:
        """Put ``value`` in Ray's object store once; units receive the value itself."""
        return self._ray.put(value)

    def _largest_node(self) -> tuple[float, float]:
        cpus = gpus = 0.0
        for node in self._ray.nodes():
            if node.get("Alive"):
                resources = node.get("Resources", {})
                cpus, gpus = max(cpus, resources.get("CPU", 0.0)), max(gpus, resources.get("GPU", 0.0))
        return cpus, gpus

    def _check_feasible(self, units: Sequence[Unit]) -> None:
        # Ray would wait forever for a unit no node can hold: say so before submitting.
        cpus, gpus = self._largest_node()
        for unit in units:
            if unit.cpus > cpus or unit.gpus > gpus:
                raise PplkitError(
                    f"{unit.name} needs {unit.cpus:g} CPUs and {unit.gpus:g} GPUs, "
                    f"the largest Ray node has {cpus:g} and {gpus:g}",
                    "add larger nodes, or lower the unit's threads (see docs/RAY.md: what each unit needs)",
                )

    def run(self, units: Sequence[Unit], on_result: OnResult | None = None) -> list[Any]:
        ray = self._ray
        if self.stopped:
            raise Cancelled()
        self._check_feasible(units)
        refs = [
            self._task.options(name=unit.name[:200], num_cpus=unit.cpus, num_gpus=unit.gpus, max_retries=self.max_retries,
                               retry_exceptions=list(TRANSIENT_ERRORS)).remote(unit.fn, *unit.args)
            for unit in units
        ]
        index = {ref: i for i, ref in enumerate(refs)}
        results: list[Any] = [None] * len(units)
        pending = list(refs)
        try:
            while pending:
                if self.stopped:
                    raise Cancelled()
                with self.waiting():
                    ready, pending = ray.wait(pending, num_returns=len(pending), timeout=POLL_S)
                for ref in ready:
                    i = index[ref]
                    try:
                        results[i] = ray.get(ref)
                    except Exception as exc:  # noqa: BLE001 - Ray raises its own types for task failures
                        raise self._failure(units[i], exc) from exc
                    if on_result is not None:
                        on_result(i, results[i])
        finally:
            for ref in pending:  # a failure or Ctrl-C: nothing more is wanted from these
                try:
                    ray.cancel(ref)
                except Exception:  # noqa: BLE001 - already finished or gone
                    pass
        return results

    def _failure(self, unit: Unit, exc: Exception) -> PplkitError:
        """The user-facing error of a unit that failed for good."""
        cause = getattr(exc, "cause", None)
        if isinstance(cause, PplkitError):  # a user mistake found on the worker: report it as it is
            return PplkitError(cause.what, cause.hint)
        if isinstance(exc, self._ray.exceptions.RayTaskError) and cause is not None:
            what = f"{type(cause).__name__}: {_first_line(cause)}"
            tries = f"tried up to {self.max_retries + 1} times" if isinstance(cause, TRANSIENT_ERRORS) else "not retried"
        else:  # the worker died, ran out of memory, or the node went away
            what = _first_line(exc)
            tries = f"tried {self.max_retries + 1} times"
        return PplkitError(f"{unit.name} failed on Ray ({what}; {tries})",
                           "finished units are kept: fix the cause and run the same command again to continue")

    def close(self) -> None:
        """Shut down the Ray instance this executor started (not one it found running)."""
        if self._owned and self._ray.is_initialized():
            self._ray.shutdown()
        self._owned = False


def _first_line(exc: BaseException) -> str:
    text = str(exc).strip()
    return text.splitlines()[0] if text else type(exc).__name__
