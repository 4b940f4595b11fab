"""Progress bars that also report when nobody watches a terminal: plain lines into a log.

A rich :class:`~rich.progress.Progress` draws on a terminal and, on a console that is not
one (output captured by a job runner, a pipe, a file), shows nothing until it stops. So
:func:`progress_bar` gives the bar on a terminal and a :class:`PlainProgress` otherwise: the
same calls (``add_task``, ``update``, ``start``, ``stop``, ``with``), a line per task every
10% of its total or every 30 s, and one when it stops.
"""

from __future__ import annotations

import dataclasses
import math
import time
from typing import Any

from rich.console import Console
from rich.progress import Progress

EVERY_FRACTION = 0.1
EVERY_SECONDS = 30.0


@dataclasses.dataclass
class _Task:
    description: str
    total: float | None
    completed: float
    fields: dict[str, Any]
    started: float
    said_bucket: int = 0  # how many tenths (every_fraction) of the total the last line had reached
    said_at: float = 0.0
    said_completed: float | None = None


class PlainProgress:
    """The calls of a rich Progress, answered with a plain line now and then (for a console that is no terminal)."""

    def __init__(self, console: Console, *, every_fraction: float = EVERY_FRACTION, every_seconds: float = EVERY_SECONDS,
                 clock: Any = time.monotonic) -> None:
        self.console = console
        self.every_fraction = every_fraction
        self.every_seconds = every_seconds
        self._clock = clock
        self._tasks: dict[int, _Task] = {}

    def add_task(self, description: str, total: float | None = None, completed: float = 0, **fields: Any) -> int:
        task_id = len(self._tasks)
        now = self._clock()
        self._tasks[task_id] = _Task(description, total, completed, dict(fields), now, said_at=now)
        return task_id

    def update(self, task_id: int, *, completed: float | None = None, total: float | None = None, advance: float | None = None,
               description: str | None = None, **fields: Any) -> None:
        task = self._tasks[task_id]
        if total is not None:
            task.total = total
        if completed is not None:
            task.completed = completed
        if advance is not None:
            task.completed += advance
        if description is not None:
            task.description = description
        task.fields.update(fields)
        now = self._clock()
        if self._bucket(task) > task.said_bucket or now - task.said_at >= self.every_seconds:
            self._say(task, now)

    def _bucket(self, task: _Task) -> int:
        """Whole steps of ``every_fraction`` done (0 without a total)."""
        return math.floor(task.completed / task.total / self.every_fraction + 1e-9) if task.total else 0

    def _say(self, task: _Task, now: float) -> None:
        if task.said_completed == task.completed:
            return
        done = f"{task.completed:,.0f}" + (f" of {task.total:,.0f} ({100 * task.completed / task.total:.0f}%)" if task.total else "")
        extra = "; ".join(dict.fromkeys(v for v in task.fields.values() if isinstance(v, str) and v.strip()))
        self.console.print(f"{task.description}: {done}, {now - task.started:.0f} s" + (f"; {extra}" if extra else ""),
                           soft_wrap=True, highlight=False, markup=False)
        task.said_bucket = self._bucket(task)
        task.said_at, task.said_completed = now, task.completed

    def start(self) -> None:
        """Nothing to draw."""

    def stop(self) -> None:
        """A last line for every task that moved since its last one."""
        now = self._clock()
        for task in self._tasks.values():
            if task.completed:
                self._say(task, now)

    def __enter__(self) -> PlainProgress:
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()


def progress_bar(*columns: Any, console: Console, transient: bool = False) -> Progress | PlainProgress:
    """A rich progress bar of ``columns`` on a terminal; :class:`PlainProgress` lines on any other console."""
    if console.is_terminal:
        return Progress(*columns, console=console, transient=transient)
    return PlainProgress(console)


__all__ = ["EVERY_FRACTION", "EVERY_SECONDS", "PlainProgress", "progress_bar"]
