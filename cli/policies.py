"""The one way commands name policies: ``--policy ID`` (repeat it, or give a comma list)."""

from __future__ import annotations

POLICY_HELP = "Zoo policy id or alias (oracle, 0.5, sr0.50); repeat it or give a comma list"


def policy_keys(values: list[str] | None) -> list[str]:
    """The policy keys of repeated ``--policy`` values, each possibly a comma list, in order.

    ``--policy 0.2 --policy 0.5,oracle`` → ``["0.2", "0.5", "oracle"]`` (``pplkit record``'s
    ``--policy`` is :class:`pplkit.record.config.RecordConfig`'s, split the same way).
    """
    return [k.strip() for value in values or [] for k in value.split(",") if k.strip()]
