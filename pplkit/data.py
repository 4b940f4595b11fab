"""Where the data shipped with pplkit is: the dataset recipes and the trained oracles.

The source tree's ``datasets/`` folder (``recipes/*.toml``, ``oracles/TASK-v3/``) is
installed with the package as its data folder ``pplkit/datasets/`` (setup.cfg maps the
package ``pplkit.datasets`` to ``datasets/``), so a wheel or ``pip install .`` has the
recipes and the shipped oracles, and an editable install finds the checkout's folder
through the same package name. The environment variable ``PPLKIT_DATA`` names another
folder of the same layout instead (``PPLKIT_DATA/recipes``, ``PPLKIT_DATA/oracles``).
Recipes name their oracle by a path relative to the recipe file (``../oracles/TASK-v3``),
so a recipe and its oracle always come from the same folder.
"""

from __future__ import annotations

import importlib.util
import os
from pathlib import Path

from pplkit.errors import PplkitError

DATA_ENV = "PPLKIT_DATA"
DATA_PACKAGE = "pplkit.datasets"
# How files name a path inside the data folder: the same in every checkout and installation.
DATA_SCHEME = "pplkit-data:"


def data_dir() -> Path:
    """The data folder: ``$PPLKIT_DATA`` if set, else the installed package data (``pplkit/datasets``)."""
    override = os.environ.get(DATA_ENV)
    if override:
        folder = Path(override).expanduser()
        if not folder.is_dir():
            raise PplkitError(f"${DATA_ENV} names {folder}, which is not a folder",
                              f"point {DATA_ENV} at a folder holding recipes/ and oracles/, or unset it")
        return folder.resolve()
    spec = importlib.util.find_spec(DATA_PACKAGE)
    locations = list(spec.submodule_search_locations or []) if spec is not None else []
    for location in locations:
        if Path(location, "recipes").is_dir():
            return Path(location).resolve()
    raise PplkitError("this pplkit installation has no data folder (recipes, shipped oracles)",
                      f"reinstall pplkit, or set {DATA_ENV} to a folder holding recipes/ and oracles/")


def recipes_dir() -> Path:
    """The folder of the shipped recipes (``pplkit build --list``)."""
    return data_dir() / "recipes"


def oracles_dir() -> Path:
    """The folder of the shipped oracles, one policy zoo per task (``oracles/TASK-v3``)."""
    return data_dir() / "oracles"


def portable_path(path: Path | str) -> str:
    """``path`` as pplkit stores it in a file: ``pplkit-data:<path in the data folder>`` for the
    shipped data (a shipped oracle's checkpoint), else the absolute path.

    A file's arrays then do not depend on where pplkit is checked out or installed, so the
    same recipe built from two checkouts has the same content checksum.
    """
    resolved = Path(path).expanduser().resolve()
    try:
        root = data_dir()
    except PplkitError:
        return str(resolved)
    try:
        return DATA_SCHEME + resolved.relative_to(root).as_posix()
    except ValueError:
        return str(resolved)

