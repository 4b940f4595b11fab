"""The whole chain from one recipe: oracle → record → label → export, incrementally (``pplkit build``).

* Entry point: :func:`pplkit.build.builder.build` (one recipe) and
  :func:`~pplkit.build.builder.build_many` (several, side by side).
* Config: :class:`pplkit.build.recipe.Recipe`, parsed and checked by
  :func:`~pplkit.build.recipe.load_recipe` from a TOML file or a shipped recipe name
  (:func:`pplkit.data.recipes_dir`).
* Output: a build folder (``zoo/``, ``rollouts.h5``, ``labels.h5``, ``dataset.h5`` …, and
  ``build.json`` with the stage keys), described by :class:`~pplkit.build.builder.BuildResult`.

Modules: :mod:`~pplkit.build.builder` (stage keys, skipping what is up to date, resuming),
:mod:`~pplkit.build.recipe` (the recipe format and its checks),
:mod:`~pplkit.build.ray_executor` (the Ray :class:`~pplkit.executor.Executor` behind
``--ray``). Build is the one package that imports every stage.
"""

import importlib
from typing import Any

__all__ = ["BuildResult", "Recipe", "build", "build_many", "load_recipe"]

_HOME = {"BuildResult": "builder", "build": "builder", "build_many": "builder", "Recipe": "recipe", "load_recipe": "recipe"}


def __getattr__(name: str) -> Any:
    # The builder imports every stage: it is imported when one of its names is used, not by every
    # import of pplkit.build.recipe.
    if name in _HOME:
        return getattr(importlib.import_module(f"pplkit.build.{_HOME[name]}"), name)
    raise AttributeError(f"module 'pplkit.build' has no attribute {name!r}")
