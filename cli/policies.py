"""The one way commands name policies: ``--policy ID`` (repeat it, or give a comma list)."""

from __future__ import annotations

from pplkit.errors import PplkitError

POLICY_HELP = "Zoo policy id or alias (oracle, 0.5, sr0.50); repeat it or give a comma list"


def policy_keys(values: list[str] | None, *, required: bool = False) -> list[str]:
    """The policy keys of repeated ``--policy`` values, each possibly a comma list, in order.

    ``--policy 0.2 --policy 0.5,oracle`` → ``["0.2", "0.5", "oracle"]``. With ``required``, no
    key at all is an error.
    """
    keys = [k.strip() for value in values or [] for k in value.split(",") if k.strip()]
    if required and not keys:
        raise PplkitError("no policy given", "pass zoo ids or aliases, e.g. --policy 0.2,0.5 or --policy random")
    return keys
