"""Label audits: how right are a dataset's preferences? (docs/LABELS.md, "How right are the labels").

:func:`audit_labels` samples labelled pairs, restores their segments' simulator states, follows
the oracle policy from them (:mod:`pplkit.label.monte_carlo`) and measures how often each
score model's labels agree with the Monte-Carlo ground truth (:mod:`pplkit.audit.stats`).

Entry point: :func:`pplkit.audit.run.audit_labels` (``pplkit audit``).
Config: :class:`pplkit.audit.config.AuditConfig`.
Output: an audit folder (audit.json, segments.csv, pairs.csv, values.npz, audit_<model>.png): :class:`AuditResult`.
"""

import importlib
from typing import Any

__all__ = ["AUDIT_FILE", "AuditConfig", "AuditResult", "audit_labels"]

_HOME = {"AuditConfig": "config", "AUDIT_FILE": "run", "AuditResult": "run", "audit_labels": "run"}


def __getattr__(name: str) -> Any:
    # audit.run (torch, through the labeller) is imported when one of its names is used, not by
    # ``pplkit audit --help``, which reads only audit.config.
    if name in _HOME:
        return getattr(importlib.import_module(f"pplkit.audit.{_HOME[name]}"), name)
    raise AttributeError(f"module 'pplkit.audit' has no attribute {name!r}")
