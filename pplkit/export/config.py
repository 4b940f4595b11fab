"""The options of the exports (``pplkit export …``, a recipe's ``[export]``), declared once.

:class:`ExportConfig` carries its option schema (:mod:`pplkit.options`): each ``pplkit export``
subcommand generates the options it uses from it, and a recipe's ``[export]`` section is
checked by it, so a value is refused the same way in both. Each format reads the fields it
needs (``reference_*`` and ``compression``: hdf5; ``cpl_*``: cpl; ``minari_*``: minari).
"""

from __future__ import annotations

import dataclasses
from typing import Any

from pplkit.options import CheckedConfig, option
from pplkit.storage.chunking import COMPRESSION_NAMES, compression_or_none

EXPORT_FORMATS = ("hdf5", "cpl", "pt", "minari")
CPL_LAYOUTS = ("pairs", "segments")


@dataclasses.dataclass(frozen=True)
class ExportConfig(CheckedConfig):
    """Every option of the exports but their inputs and outputs (docs/EXPORT.md).

    Attributes:
        formats: recipes only: the formats a build writes (hdf5, cpl, pt, minari).
        reference_episodes: random and oracle episodes for the reference scores (``None`` =
            the rollouts' own random/oracle episodes, else 10 recorded); hdf5 and minari.
        reference_seed: seed of those episodes.
        compression: HDF5 compression of an hdf5 export (``None``, ``gzip``, ``lzf``).
        cpl_layout: ``pairs`` (a-halves then b-halves, CPL's comparison mode) or ``segments``
            (distinct segments and score keys, CPL's rank mode).
        cpl_compress: ``np.savez_compressed`` for the CPL npz.
        minari_jpeg: with images, Minari's JPEG encoding (lossy) instead of raw frames.
    """

    formats: tuple[str, ...] = option(("hdf5",), choices=EXPORT_FORMATS, cli=False,
                                      help="Formats a build writes: hdf5, cpl, pt, minari.")
    reference_episodes: int | None = option(
        None, positive=True, hint="pass e.g. --reference-episodes 10",
        help="Record N episodes each of a random policy and of the --oracle for the reference scores "
             "(default: take them from the rollouts' random/oracle episodes, else record 10).")
    reference_seed: int = option(0, seed=True, help="Seed of the reference episodes.")
    compression: str | None = option(None, parse=compression_or_none, choices=COMPRESSION_NAMES,
                                     help="HDF5 compression: none (default), gzip or lzf.")
    cpl_layout: str = option("pairs", flag="--layout", choices=CPL_LAYOUTS,
                             help="pairs: a-halves then b-halves, key 'label' (CPL mode comparison); "
                                  "segments: distinct segments and score keys (CPL mode rank).")
    cpl_compress: bool = option(False, cli=False,
                                help="Recipes: np.savez_compressed (smaller, slower); default: np.savez. The command "
                                     "line says --compression gzip.")
    minari_jpeg: bool = option(True, flag="--jpeg", off_flag="--no-jpeg",
                               help="With images: Minari's default JPEG encoding (lossy, small), or raw frames "
                                    "(exact, 12 KiB a 64×64 frame; needs minari 0.5.4). Default: JPEG.")

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


__all__ = ["CPL_LAYOUTS", "EXPORT_FORMATS", "ExportConfig"]
