"""Reading a file's arrays, checked against the schema: into memory, or as on-disk views.

:func:`read_arrays` opens a file with :func:`pplkit.storage.safe_open.open_h5`'s checks,
checks every array's dtype, declared size and shape against :mod:`pplkit.storage.schema`,
and returns the arrays with the root attributes; arrays named by its ``lazy`` prefixes come
back as :class:`pplkit.storage.views.DiskArray` views that read rows when asked for.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from pplkit.errors import DatasetFileError
from pplkit.storage.safe_open import check_declared_size, check_dtype, list_arrays, open_h5, read_attr
from pplkit.storage.schema import resolve_dims, spec_for, specs_for_kind
from pplkit.storage.views import DiskArray, FileHandle


def read_arrays(
    path: Path | str, kinds: tuple[str, ...] | None = None, names: list[str] | None = None,
    lazy: tuple[str, ...] = (),
) -> tuple[dict[str, Any], dict[str, Any]]:
    """Load arrays (all, or ``names``) and root attributes into memory, checking shapes.

    Strings come back as ``object`` arrays of ``str``. Numeric arrays whose name starts with
    one of the ``lazy`` prefixes (e.g. ``"steps/"``) come back as read-only on-disk views
    (:class:`pplkit.storage.views.DiskArray`, sharing one handle of the file), checked the
    same way but not read. Checksums are not verified here (``pplkit validate`` does that).
    """

    path = Path(path)
    handle = FileHandle(path, kinds) if lazy else None
    with open_h5(path, kinds) as f:
        try:
            datasets = list_arrays(f)
            kind = read_attr(f, "kind")
            attrs = {k: read_attr(f, k) for k in f.attrs.keys()}
            selected = datasets if names is None else {n: datasets[n] for n in names if n in datasets}
            missing = [s.name for s in specs_for_kind(kind) if s.is_required(kind) and "*" not in s.name and s.name not in datasets]
            if names is None and missing:
                raise DatasetFileError(f"{path} lacks required array {missing[0]}", "the file is damaged or incomplete")
            arrays: dict[str, np.ndarray | DiskArray] = {}
            for name, ds in selected.items():
                spec = spec_for(name)
                if spec is None:
                    continue  # unknown extra arrays are allowed and ignored
                check_dtype(ds, name, spec.dtype, path)
                check_declared_size(ds, name)
                if spec.dtype == "str":
                    text = [x.decode("utf-8") if isinstance(x, bytes) else str(x) for x in ds[()]]
                    arrays[name] = np.array(text, dtype=object).reshape(ds.shape)
                elif handle is not None and name.startswith(lazy) and ds.ndim >= 1:
                    arrays[name] = DiskArray(handle, name, ds.shape, ds.dtype)
                else:
                    arrays[name] = ds[()]
        except DatasetFileError:
            raise
        except Exception as exc:  # noqa: BLE001 - damaged files raise OSError, KeyError, ...
            raise DatasetFileError(f"{path} is damaged ({type(exc).__name__}: {exc})", "re-create it, or restore a copy") from exc
    _, problems = resolve_dims({n: tuple(a.shape) for n, a in arrays.items()})
    if problems:
        raise DatasetFileError(f"{path}: {problems[0]}", "the file is damaged; run pplkit validate")
    return arrays, attrs

