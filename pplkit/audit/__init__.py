"""Label audits: how right are a dataset's preferences? (docs/LABELS.md, "How right are the labels").

:func:`audit_labels` samples labelled pairs, restores their segments' simulator states, follows
the oracle policy from them (:mod:`pplkit.label.monte_carlo`) and measures how often each
score model's labels agree with the Monte-Carlo ground truth (:mod:`pplkit.audit.stats`).

Entry point: :func:`pplkit.audit.run.audit_labels` (``pplkit audit``).
Config: :class:`pplkit.audit.config.AuditConfig`.
Output: an audit folder (audit.json, segments.csv, pairs.csv, values.npz, audit_<model>.png): :class:`AuditResult`.
"""

from pplkit.audit.config import AuditConfig
from pplkit.audit.run import AUDIT_FILE, AuditResult, audit_labels

__all__ = ["AUDIT_FILE", "AuditConfig", "AuditResult", "audit_labels"]
