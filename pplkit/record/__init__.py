"""Stage 2, record: episodes of behaviour policies, every step tagged with its policy and exact log-prob.

* Entry point: :func:`pplkit.record.recorder.record_rollouts` (``pplkit record``).
* Config: :class:`pplkit.record.config.RecordConfig` (every option of ``pplkit record`` and of
  a recipe's ``[record]``); :func:`~pplkit.record.config.resolve_behaviours` turns its policy
  keys into the :class:`~pplkit.record.recorder.Behaviour` list (a policy zoo of
  :mod:`pplkit.oracle`, or ``random``/``scripted`` without one).
* Output: a rollouts file (schema v1, ``kind = "rollouts"``), read back as
  :class:`pplkit.storage.rollouts.Rollouts`; the call returns a
  :class:`~pplkit.record.recorder.RecordResult`.

Modules: :mod:`~pplkit.record.recorder` (the batched stepping loop, seeding, assembling the
file), :mod:`~pplkit.record.policies` (one class per behaviour kind, with its log-density),
:mod:`~pplkit.record.numpy_actor` (the SAC actor's forward in numpy),
:mod:`~pplkit.record.journal` (the crash-safe per-episode journal behind ``--resume``),
:mod:`~pplkit.record.config` (the options and the behaviours they name),
:mod:`~pplkit.record.sim_state` (a MuJoCo step's simulator state: capture and exact restore).
Record never imports :mod:`pplkit.label`: labels are made from the file, not the loop.
"""

from typing import Any

__all__ = ["Behaviour", "RecordResult", "record_rollouts", "zoo_behaviours"]


def __getattr__(name: str) -> Any:
    # The recorder (torch, SB3) is imported when one of its names is used, not by every import of
    # a module of this package: a render worker needs sim_state and journal, and would pay seconds.
    if name in __all__:
        from pplkit.record import recorder

        return getattr(recorder, name)
    raise AttributeError(f"module 'pplkit.record' has no attribute {name!r}")
