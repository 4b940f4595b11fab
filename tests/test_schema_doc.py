"""docs/SCHEMA.md documents every array of the schema, and its h5py-only example runs."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest

from pplkit.storage.h5 import write_h5
from pplkit.storage.labels import write_labels
from pplkit.storage.rollouts import write_rollouts
from pplkit.storage.schema import ARRAYS, LABEL_ROOT_ATTRS, ROOT_ATTRS, STEP_ROOT_ATTRS
from tests.storage_helpers import random_rollouts
from tests.test_storage import small_labels

SCHEMA_MD = Path(__file__).resolve().parents[1] / "docs" / "SCHEMA.md"


def test_every_array_is_documented_with_shape_and_dtype():
    text = SCHEMA_MD.read_text()
    for spec in ARRAYS:
        shape = f"({', '.join(spec.shape)}{',' if len(spec.shape) == 1 else ''})"
        row = re.search(rf"^\| `{re.escape(spec.name)}` \| (.*?) \| (.*?) \|", text, re.M)
        assert row, f"{spec.name} is not documented in SCHEMA.md"
        assert row.group(1) == shape and row.group(2) == spec.dtype, spec.name
    for attr in ROOT_ATTRS + STEP_ROOT_ATTRS + LABEL_ROOT_ATTRS:
        assert f"`{attr}`" in text, f"root attribute {attr} is not documented"


def example_code() -> str:
    text = SCHEMA_MD.read_text()
    section = text.split("## Reading with h5py alone", 1)[1]
    return re.search(r"```python\n(.*?)```", section, re.S).group(1)


@pytest.mark.slow
def test_example_reads_a_real_file_with_h5py_only(tmp_path, capsys):
    r = random_rollouts("button-press-v3", episodes=2, max_steps=12)
    lb = small_labels(r)
    arrays = {**r.to_arrays(), **lb.to_arrays()}
    path = tmp_path / "dataset.h5"
    write_h5(path, "dataset", arrays, {**r.root_attrs(), **lb.root_attrs()}, group_attrs=lb.group_attrs())
    code = example_code()
    assert "pplkit" not in code.replace("pplkit file", "")
    exec(compile(code.replace('"dataset.h5"', repr(str(path))), "SCHEMA.md", "exec"), {})
    out = capsys.readouterr().out
    assert "dataset episode 0: 12 steps by random" in out
    assert "dataset 3 pairs; first label 0.0" in out and "obs_a (3, 4, 39)" in out
    assert "label definitions 3" in out
    # the example's gather equals the segment rows
    start = lb.segment_step_index[lb.pair_a]
    np.testing.assert_array_equal(r.observations[start[0]:start[0] + 4], r.observations[start[0] + np.arange(4)])


def test_example_reads_every_kind_of_pplkit_file(tmp_path, capsys):
    # The page says the example reads any pplkit file: a rollouts file (no pairs) and a labels
    # file (no steps) too, not only a dataset.
    r = random_rollouts("Pendulum-v1", episodes=2, max_steps=10)
    lb = small_labels(r)
    write_rollouts(tmp_path / "rollouts.h5", r)
    write_labels(tmp_path / "labels.h5", lb)
    code = example_code()
    for name in ("rollouts.h5", "labels.h5"):
        exec(compile(code.replace('"dataset.h5"', repr(str(tmp_path / name))), "SCHEMA.md", "exec"), {})
    out = capsys.readouterr().out
    assert "rollouts episode 0: 10 steps by random" in out and "rollouts 3 pairs" not in out
    assert "labels 3 pairs; first label 0.0 (1 = a preferred); rows_a (3, 4)" in out
    assert "labels episode 0" not in out and "obs_a" not in out
