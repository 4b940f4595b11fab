"""Stage 2, record: episodes of behaviour policies, every step tagged with its policy and exact log-prob.

* Entry point: :func:`pplkit.record.recorder.record_rollouts` (``pplkit record``), which takes
  a :class:`~pplkit.record.config.RecordConfig` whole, the env and the behaviours.
* Config: :class:`pplkit.record.config.RecordConfig` (every option of ``pplkit record`` and of
  a recipe's ``[record]``, checked once when built); :func:`~pplkit.record.config.resolve_behaviours`
  turns its policy keys into the :class:`~pplkit.record.behaviours.Behaviour` list (a policy
  zoo of :mod:`pplkit.oracle`, or ``random``/``scripted`` without one).
* Output: a rollouts file (schema v1, ``kind = "rollouts"``), read back as
  :class:`pplkit.storage.rollouts.Rollouts`; the call returns a
  :class:`~pplkit.record.recorder.RecordResult`.

Modules, one concept each: :mod:`~pplkit.record.config` (the options and the behaviours they
name), :mod:`~pplkit.record.recorder` (the entry point: checks, loop, store and assembly put
together), :mod:`~pplkit.record.behaviours` (what is recorded: a policy-table row and its
sampler, and their factories), :mod:`~pplkit.record.policies` (one class per behaviour kind,
with its log-density), :mod:`~pplkit.record.numpy_actor` (the SAC actor's forward in numpy),
:mod:`~pplkit.record.checks` (what is refused before the first step),
:mod:`~pplkit.record.seeding` (every episode's env seed and noise stream),
:mod:`~pplkit.record.slot` (one env of the batch and its episode's buffers),
:mod:`~pplkit.record.loop` (the batched stepping loop, and its executor units),
:mod:`~pplkit.record.store` (where finished episodes go: the journal or memory),
:mod:`~pplkit.record.journal` (the crash-safe per-episode journal behind ``--resume``),
:mod:`~pplkit.record.assemble` (the episodes as the file's columnar arrays),
:mod:`~pplkit.record.sim_state` (a MuJoCo step's simulator state: capture and exact restore).
Record never imports :mod:`pplkit.label`: labels are made from the file, not the loop.

The names of the Python API are importable from the package itself (``from pplkit.record
import record_rollouts, RecordConfig, zoo_behaviours``), each loaded when first used.
"""

from importlib import import_module
from typing import Any

# name → the module that defines it. The recorder (torch, SB3) is imported when one of its names
# is used, not by every import of a module of this package: a render worker needs sim_state and
# journal, and would pay seconds.
_HOME = {
    "RecordConfig": "config", "resolve_behaviours": "config",
    "RecordResult": "recorder", "record_rollouts": "recorder",
    "Behaviour": "behaviours", "behaviour_from_model": "behaviours", "callable_behaviour": "behaviours",
    "random_behaviour": "behaviours", "scripted_behaviour": "behaviours", "zoo_behaviours": "behaviours",
    "RecordProgress": "loop", "PolicyStats": "assemble", "episode_streams": "seeding", "journal_dir": "journal",
}

__all__ = sorted(_HOME)


def __getattr__(name: str) -> Any:
    if name in _HOME:
        return getattr(import_module(f"pplkit.record.{_HOME[name]}"), name)
    raise AttributeError(f"module 'pplkit.record' has no attribute {name!r}")
