"""Stage 3, label: rollouts + oracle → segments, pairs, scores, preference labels and policy labels.

* Entry point: :func:`pplkit.label.labeller.label_rollouts` (``pplkit label``); without files,
  :func:`~pplkit.label.labeller.build_labels`.
* Config: :class:`pplkit.label.config.LabelConfig` (every option of ``pplkit label``), checked once, when built.
* Oracle: what ``pplkit label --oracle`` loads (:func:`pplkit.oracle.zoo_models.load_oracle`), or
  :class:`pplkit.label.ModelOracle` around an in-memory SB3 SAC.
* Output: a labels file (schema v1, ``kind = "labels"``), returned and read back as
  :class:`pplkit.storage.labels.Labels`.

Modules, in the order the stage runs them: :mod:`~pplkit.label.config` (the options and their
rules), :mod:`~pplkit.label.oracle_input` (the oracle: loaded, checked against the rollouts),
:mod:`~pplkit.label.labeller` (the stage, read → segments → scores → pairs → labels → write:
seeds, provenance), :mod:`~pplkit.label.segments` (windows inside episodes and pairings),
:mod:`~pplkit.label.policy_labels` (PPL's policy labels of the segments),
:mod:`~pplkit.label.scores` (the score models: segment scores from per-step quantities),
:mod:`~pplkit.label.critic_pass` (the per-step passes over a run's steps, here or as executor units),
:mod:`~pplkit.label.critic` (the oracle's Q, V, V_soft and KL at recorded steps),
:mod:`~pplkit.label.critic_config` (the critic pass's settings and memory bound, torch-free),
:mod:`~pplkit.label.step_estimates` (what the pass returns: per-step estimates and its counts),
:mod:`~pplkit.label.step_noise` (seeded draws keyed by step, so batching changes no number),
:mod:`~pplkit.label.discounting` (discounted sums within episodes, in O(T)),
:mod:`~pplkit.label.truncation` (the KL tail of policy-regret after a time-limited episode's end),
:mod:`~pplkit.label.monte_carlo` (oracle rollouts from restored simulator states: mc-advantage's values,
and ``pplkit audit``'s ground truth),
:mod:`~pplkit.label.preferences` (label models and B-Pref's corruptions: scores → labels),
:mod:`~pplkit.label.ranked_lists` (LiRE's ranked lists),
:mod:`~pplkit.label.kl_bound` (what the KL's log-std floor changed),
:mod:`~pplkit.label.analysis` (label balance, score agreement, plots of a labels file).
The maths is written down in docs/LABELS.md.
"""

import importlib
from typing import Any

__all__ = ["LabelConfig", "ModelOracle", "build_labels", "label_rollouts"]

_HOME = {"LabelConfig": "config", "ModelOracle": "oracle_input", "build_labels": "labeller",
         "label_rollouts": "labeller"}


def __getattr__(name: str) -> Any:
    # The labeller (torch) is imported when one of its names is used, not by every import of a module of
    # this package: ``pplkit --help`` reads LabelConfig's and PlotConfig's options without torch.
    if name in _HOME:
        return getattr(importlib.import_module(f"pplkit.label.{_HOME[name]}"), name)
    raise AttributeError(f"module 'pplkit.label' has no attribute {name!r}")
