"""JSON form of Gymnasium spaces, so files record them and rebuild them exactly.

Infinite bounds are written as the strings ``"inf"`` / ``"-inf"`` (plain JSON has no infinity).
"""

from __future__ import annotations

import json
from typing import TYPE_CHECKING, Any

import numpy as np

from pplkit.errors import PplkitError

if TYPE_CHECKING:  # gymnasium is imported where a space is converted, not with every storage module
    import gymnasium as gym


def _encode(values: np.ndarray) -> Any:
    def enc(x: float) -> Any:
        if np.isposinf(x):
            return "inf"
        if np.isneginf(x):
            return "-inf"
        return float(x)

    flat = [enc(x) for x in np.asarray(values, dtype=np.float64).ravel()]
    return np.array(flat, dtype=object).reshape(values.shape).tolist() if values.shape else flat[0]


def _decode(values: Any, shape: tuple[int, ...], dtype: np.dtype) -> np.ndarray:
    def dec(x: Any) -> float:
        return float(x)  # float("inf") / float("-inf") parse the strings

    array = np.vectorize(dec, otypes=[np.float64])(np.array(values, dtype=object))
    return np.broadcast_to(array, shape).astype(dtype)


def space_to_dict(space: gym.Space) -> dict[str, Any]:
    """A JSON-ready description of ``space`` (Box, Discrete, MultiDiscrete, MultiBinary, Dict, Tuple)."""
    import gymnasium as gym

    if isinstance(space, gym.spaces.Box):
        return {
            "type": "Box",
            "shape": list(space.shape),
            "dtype": str(space.dtype),
            "low": _encode(space.low),
            "high": _encode(space.high),
        }
    if isinstance(space, gym.spaces.Discrete):
        return {"type": "Discrete", "n": int(space.n), "start": int(space.start)}
    if isinstance(space, gym.spaces.MultiDiscrete):
        return {"type": "MultiDiscrete", "nvec": np.asarray(space.nvec).tolist()}
    if isinstance(space, gym.spaces.MultiBinary):
        return {"type": "MultiBinary", "n": np.asarray(space.n).tolist()}
    if isinstance(space, gym.spaces.Dict):
        return {"type": "Dict", "spaces": {k: space_to_dict(s) for k, s in space.spaces.items()}}
    if isinstance(space, gym.spaces.Tuple):
        return {"type": "Tuple", "spaces": [space_to_dict(s) for s in space.spaces]}
    raise PplkitError(f"cannot store space {space}", "pplkit stores Box, Discrete, MultiDiscrete, MultiBinary, Dict and Tuple")


def space_from_dict(data: dict[str, Any]) -> gym.Space:
    """Inverse of :func:`space_to_dict`; raises :class:`PplkitError` on a malformed description."""
    import gymnasium as gym

    try:
        kind = data["type"]
        if kind == "Box":
            shape = tuple(int(n) for n in data["shape"])
            dtype = np.dtype(data["dtype"])
            return gym.spaces.Box(
                low=_decode(data["low"], shape, dtype), high=_decode(data["high"], shape, dtype),
                shape=shape, dtype=dtype,
            )
        if kind == "Discrete":
            return gym.spaces.Discrete(int(data["n"]), start=int(data.get("start", 0)))
        if kind == "MultiDiscrete":
            return gym.spaces.MultiDiscrete(data["nvec"])
        if kind == "MultiBinary":
            return gym.spaces.MultiBinary(data["n"])
        if kind == "Dict":
            return gym.spaces.Dict({k: space_from_dict(v) for k, v in data["spaces"].items()})
        if kind == "Tuple":
            return gym.spaces.Tuple([space_from_dict(v) for v in data["spaces"]])
    except (KeyError, TypeError, ValueError) as exc:
        raise PplkitError(f"malformed space description ({exc})") from exc
    raise PplkitError(f"unknown space type {data.get('type')!r}")


def space_to_json(space: gym.Space) -> str:
    """Canonical JSON of a space."""
    return json.dumps(space_to_dict(space), sort_keys=True)


def space_from_json(text: str) -> gym.Space:
    """Parse :func:`space_to_json` output."""
    try:
        data = json.loads(text)
    except (TypeError, ValueError) as exc:
        raise PplkitError(f"space description is not JSON: {str(text)[:80]!r}") from exc
    if not isinstance(data, dict):
        raise PplkitError("space description is not a JSON object")
    return space_from_dict(data)
