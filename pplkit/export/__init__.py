"""Stage 4, export: one self-contained dataset file, and the layouts other tools read.

* Entry point: :func:`pplkit.export.hdf5.export_hdf5` (``pplkit export hdf5``), and
  :func:`~pplkit.export.minari.export_minari`, :func:`~pplkit.export.cpl.export_cpl`,
  :func:`~pplkit.export.pt.export_pt` for the other layouts.
* Config: :class:`~pplkit.export.config.ExportConfig`, checked when built; every exporter takes
  it whole, first (``export_hdf5(config, labels, out, …)``) and reads the fields of its format.
* Output: a schema-v1 ``dataset`` file (read by :func:`pplkit.load`) or the target tool's
  layout; each call returns an :class:`~pplkit.export.source.ExportResult`.

* :mod:`pplkit.export.hdf5` — ``pplkit export hdf5``: rollouts + labels in one schema-v1
  ``dataset`` file (what :func:`pplkit.load` and h5py-only code read);
* :mod:`pplkit.export.minari` — a Minari dataset (HDF5 backend) plus a preference sidecar;
* :mod:`pplkit.export.cpl` — the segment ``.npz`` that CPL's ``FeedbackBuffer`` reads;
* :mod:`pplkit.export.pt` — Preference-Transformer / Uni-RLHF query arrays (npz or HDF5).

Every exporter takes a labels file (its rollouts file found through the labels' provenance
and checked by content checksum) or an exported dataset file, converts pplkit's label
convention (1 = segment ``a`` preferred, 0 = ``b``, 0.5 = tie) to the target's, and writes
atomically. See ``docs/EXPORT.md``.
"""

import importlib
from typing import Any

__all__ = ["ExportConfig", "ExportSource", "export_cpl", "export_hdf5", "export_minari", "export_pt", "load_source"]

_HOME = {"ExportConfig": "config", "export_cpl": "cpl", "export_hdf5": "hdf5", "export_minari": "minari",
         "export_pt": "pt", "ExportSource": "source", "load_source": "source"}


def __getattr__(name: str) -> Any:
    # Each exporter is imported when its name is used: ``pplkit export --help`` reads only export.config.
    if name in _HOME:
        return getattr(importlib.import_module(f"pplkit.export.{_HOME[name]}"), name)
    raise AttributeError(f"module 'pplkit.export' has no attribute {name!r}")
