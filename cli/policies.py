"""The one way commands name policies: ``--policy ID`` (repeat it, or give a comma list)."""

from __future__ import annotations

from pplkit.options import comma_items

POLICY_HELP = "Zoo policy id or alias (oracle, 0.5, sr0.50); repeat it or give a comma list"


def policy_keys(values: list[str] | None) -> list[str]:
    """The policy keys of repeated ``--policy`` values, each possibly a comma list, in order.

    ``--policy 0.2 --policy 0.5,oracle`` → ``["0.2", "0.5", "oracle"]``: the split of
    :func:`pplkit.options.comma_items`, the one that ``pplkit record``'s ``--policy``
    (:class:`pplkit.record.config.RecordConfig`'s, a tuple option) goes through.
    """
    return [k for value in values or [] for k in comma_items(value)]
