"""What a dataset file says about itself, read from its attributes and shapes: sizes, scores, provenance,
reference scores, env, spaces, policies and frames (:class:`DatasetInfo`, the base of
:class:`pplkit.loader.dataset.PreferenceDataset`)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from pplkit.errors import DatasetFileError, PplkitError
from pplkit.storage.safe_open import json_attr


class DatasetInfo:
    """The metadata of an opened dataset file (see the module docstring).

    The opener (:class:`pplkit.loader.dataset.PreferenceDataset`) sets ``path``, ``attrs``
    (root attributes), ``lazy`` (whether per-step arrays stay on disk), ``_shapes`` (every
    schema array's shape), ``_arrays`` (the arrays read into memory, which always include the
    per-episode, per-segment, per-pair and policy tables) and ``_group_attrs`` (the
    ``policy_labels`` group's attributes).
    """

    path: Path
    attrs: dict[str, Any]
    lazy: bool
    _shapes: dict[str, tuple[int, ...]]
    _arrays: dict[str, Any]
    _group_attrs: dict[str, dict[str, Any]]

    def __len__(self) -> int:
        return int(self._shapes["pairs/a"][0])

    def __repr__(self) -> str:
        mode = "lazy" if self.lazy else "in RAM"
        return (f"PreferenceDataset({str(self.path)!r}, {len(self)} pairs, {self.n_segments} segments of {self.segment_length} "
                f"steps, {self.n_episodes} episodes, env {self.env_description.env_id}, {mode})")

    @property
    def n_segments(self) -> int:
        """Number of segments K."""
        return int(self._shapes["segments/step_index"][0])

    @property
    def n_steps(self) -> int:
        """Number of recorded steps T."""
        return int(self._shapes["steps/rewards"][0])

    @property
    def n_episodes(self) -> int:
        """Number of recorded episodes E."""
        return int(self._shapes["episodes/offset"][0])

    @property
    def segment_length(self) -> int:
        """Segment length L."""
        try:
            return int(self.attrs["segment_length"])
        except (KeyError, TypeError, ValueError) as exc:
            raise DatasetFileError(f"{self.path} lacks a valid segment_length attribute") from exc

    @property
    def label_score(self) -> str:
        """The score model the labels use (a key of :attr:`scores`)."""
        return str(self.attrs.get("label_score", ""))

    @property
    def label_definitions(self) -> int:
        """The file's ``label_definitions`` (docs/SCHEMA.md): 3 for current labels, 1 for files written before it."""
        try:
            return int(self.attrs.get("label_definitions", 1))
        except (TypeError, ValueError) as exc:
            raise DatasetFileError(f"{self.path}: malformed label_definitions attribute") from exc

    @property
    def scores(self) -> dict[str, np.ndarray]:
        """Segment scores ``(K,) float64`` by score model."""
        return {n.split("/", 1)[1]: v for n, v in self._arrays.items() if n.startswith("scores/")}

    @property
    def _has_policy_labels(self) -> bool:
        return "policy_labels/log_prob" in self._shapes

    @property
    def has_policy_labels(self) -> bool:
        """Whether segments carry policy labels (batches then hold ``log_prob_a`` …)."""
        return self._has_policy_labels

    @property
    def policy_label_mode(self) -> str | None:
        """``true``, ``pseudo`` or ``noisy``; ``None`` without policy labels."""
        return str(self._group_attrs.get("policy_labels", {}).get("mode", "true")) if self._has_policy_labels else None

    def _json_attr(self, key: str, required: bool = True) -> Any:
        return json_attr(self.attrs, key, self.path, required=required, hint="re-export it with pplkit export hdf5")

    @property
    def provenance(self) -> dict[str, Any]:
        """How the labels were made (score/label models, oracle, seeds, source files)."""
        return self._json_attr("provenance")

    @property
    def reference_scores(self) -> dict[str, Any] | None:
        """``{"ref_min_score", "ref_max_score", "random": {...}, "oracle": {...}}`` or ``None``."""
        return self._json_attr("reference_scores", required=False)

    def normalized_score(self, returns: np.ndarray | float) -> np.ndarray:
        """D4RL-style ``(R − ref_min) / (ref_max − ref_min)``; raises without both references."""
        ref = self.reference_scores or {}
        lo, hi = ref.get("ref_min_score"), ref.get("ref_max_score")
        if lo is None or hi is None or hi == lo:
            raise PplkitError(f"{self.path} has no usable reference scores", "re-export with pplkit export hdf5 --reference-episodes N")
        return (np.asarray(returns, dtype=np.float64) - lo) / (hi - lo)

    @property
    def env_description(self) -> Any:
        """The :class:`pplkit.envs.EnvDescription` the data was recorded in."""
        from pplkit.envs import EnvDescription

        try:
            return EnvDescription.from_json(self.attrs["env_description"])
        except (KeyError, PplkitError) as exc:
            raise DatasetFileError(f"{self.path} has no valid env_description attribute", "re-export it") from exc

    def make_env(self, seed: int | None = None) -> Any:
        """Rebuild the environment (same id, kwargs, time limit; ``seed`` overrides the recorded one)."""
        from pplkit.envs import make_env

        desc = self.env_description
        return make_env(desc if seed is None else desc.with_seed(seed))

    def _space(self, key: str) -> Any:
        from pplkit.storage.spaces import space_from_json

        try:
            return space_from_json(self.attrs[key])
        except (KeyError, PplkitError) as exc:
            raise DatasetFileError(f"{self.path} has no valid {key} attribute", "re-export it") from exc

    @property
    def observation_space(self) -> Any:
        """The Gymnasium observation space of the env."""
        return self._space("observation_space")

    @property
    def action_space(self) -> Any:
        """The Gymnasium action space of the env."""
        return self._space("action_space")

    @property
    def policies(self) -> Any:
        """The behaviour-policy table as a pandas DataFrame (row = policy index in batches)."""
        from pplkit.storage.rollouts import policies_frame, policies_from_arrays

        return policies_frame(policies_from_arrays(self._arrays))


    @property
    def has_images(self) -> bool:
        """Whether the file has rendered frames (batches then hold ``image_a``/``image_b``)."""
        return "frames/image" in self._shapes or "frames/step_index" in self._shapes

    @property
    def image_shape(self) -> tuple[int, int, int] | None:
        """``(H, W, 3)`` of the frames, or ``None`` without frames."""
        if not self.has_images:
            return None
        _, height, width, channels = self._shapes["frames/image"]  # (F, H, W, 3): the reader checked it
        return (height, width, channels)

    @property
    def render(self) -> dict[str, Any] | None:
        """How the frames were rendered (size, camera, backend, MuJoCo version …), or ``None`` without frames."""
        return self._json_attr("render") if self.has_images else None
