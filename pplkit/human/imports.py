"""Imports of existing human label sets into human-labels files (``pplkit import-labels``).

Three formats, each read into plain arrays first (:class:`RawLabels`), then matched to the
rollouts file they refer to (:func:`match_to_rollouts`) and written by
:func:`pplkit.human.answers.write_human_labels`:

* ``pt`` — Preference Transformer's human label sets: per query, the first step row of
  segment 1 (``human_indices``), of segment 2 (``human_indices_2``) and the label
  (``human_labels``: 0 = segment 1 better, 1 = segment 2 better, −1 = equally good; one-hot
  rows ``[1, 0]`` / ``[0, 1]`` / ``[0.5, 0.5]`` are read too); every segment is
  ``query_length`` steps (PT's ``--query_len``, not stored in its files). PT ships these as
  Python pickles, which pplkit never opens (a pickle runs code when loaded): convert them once,
  yourself, to ``.npy`` (docs/HUMAN.md, "Importing"), then pass the folder of the three
  ``.npy`` files or one ``.npz`` holding the three arrays (and optionally ``query_length``).
* ``uni-rlhf`` — Uni-RLHF's annotation export: ``label.csv`` (one row per query with
  ``start_indices_1``, ``end_indices_1``, ``start_indices_2``, ``end_indices_2`` and ``label``,
  a JSON-like object ``{annotator id: {question: option}}``; options of a comparative question:
  0 = left better, 1 = equal, 2 = right better), next to a ``meta_data.json`` whose
  ``query_length`` (if any) must match. Pass the CSV, its folder or the exported ``.zip``.
* ``csv`` — a plain CSV with a ``label`` column (``a``/``b``/``equal``/``unsure`` or
  ``1``/``0``/``0.5``), optional ``annotator``, ``wall_time``, ``response_seconds``, and the
  pair as either ``episode_a, start_a, episode_b, start_b, length`` (segments in episode
  time), ``step_a, step_b, length`` (first step rows of ``steps/*``), or ``pair`` (a row of
  ``pairs/*`` of the ``--labels`` file).

Step rows are rows of the rollouts file's ``steps/*`` (all episodes back to back); a segment
of length L from row s is steps s … s + L − 1 and must lie inside one episode. Anything that
does not fit — rows outside the data, a segment over an episode end, lengths that differ,
unknown labels, a file of another format — is one :class:`PplkitError` naming it.
"""

from __future__ import annotations

import csv
import dataclasses
import io
import json
import math
import zipfile
from pathlib import Path
from typing import Any

import numpy as np

from pplkit.errors import PplkitError
from pplkit.human.answers import Answer, Segment, pair_key, write_human_labels
from pplkit.storage.labels import Labels, read_labels
from pplkit.storage.paths import refuse_overlap
from pplkit.storage.rollouts import read_rollouts

FORMATS = ("pt", "uni-rlhf", "csv")
SOURCE_OF_FORMAT = {"pt": "import:pt", "uni-rlhf": "import:uni-rlhf", "csv": "import:csv"}
# Preference Transformer's labels: 0 = first better, 1 = second better, −1 = equal
PT_CHOICE = {0: "a", 1: "b", -1: "equal"}
# Uni-RLHF's comparative options: 0 = left better, 1 = equal, 2 = right better
UNI_RLHF_CHOICE = {0: "a", 1: "equal", 2: "b"}
CSV_CHOICE = {"a": "a", "b": "b", "equal": "equal", "unsure": "unsure", "1": "a", "0": "b", "0.5": "equal",
              "1.0": "a", "0.0": "b", ".5": "equal"}
MAX_CSV_BYTES = 256 << 20
PT_KEYS = {"first": ("human_indices", "indices", "indices_1", "start_indices", "start_indices_1"),
           "second": ("human_indices_2", "indices_2", "start_indices_2"),
           "label": ("human_labels", "human_label", "label_human", "labels", "label")}


@dataclasses.dataclass
class RawLabels:
    """An imported label set as read, before it meets the rollouts.

    Per answer i: ``choice[i]`` (a / b / equal / unsure), ``annotator[i]``; and the pair as
    step rows ``step_a``, ``step_b (n,) int64`` with ``length (n,) int64``, or as segments
    ``episode_a``, ``start_a``, ``episode_b``, ``start_b``, or as ``pair (n,)`` rows of a
    labels file. ``wall_time``/``response_seconds (n,)`` NaN where unknown; ``where[i]`` names the
    answer in messages (``row 3``); ``info``: what the reader found (for provenance).
    """

    choice: list[str]
    annotator: list[str]
    where: list[str]
    length: np.ndarray | None = None
    step_a: np.ndarray | None = None
    step_b: np.ndarray | None = None
    episode_a: np.ndarray | None = None
    start_a: np.ndarray | None = None
    episode_b: np.ndarray | None = None
    start_b: np.ndarray | None = None
    pair: np.ndarray | None = None
    wall_time: np.ndarray | None = None
    response_seconds: np.ndarray | None = None
    info: dict[str, Any] = dataclasses.field(default_factory=dict)

    @property
    def n(self) -> int:
        """Number of answers."""
        return len(self.choice)


# ---------------------------------------------------------------------------- readers


def _load_npy(path: Path) -> np.ndarray:
    try:
        return np.load(path, allow_pickle=False)
    except ValueError as exc:  # object arrays need pickles: refused
        raise PplkitError(f"{path} holds Python objects, which pplkit does not unpickle ({exc})",
                          "save plain numeric arrays (np.save(path, np.asarray(x, dtype=np.int64)))") from exc
    except OSError as exc:
        raise PplkitError(f"{path} is not a numpy .npy/.npz file ({exc})",
                          "convert Preference Transformer's pickles to .npy first (docs/HUMAN.md, \"Importing\")") from exc


def _pick(arrays: dict[str, np.ndarray], role: str, source: Path) -> np.ndarray:
    for key in PT_KEYS[role]:
        if key in arrays:
            return arrays[key]
    raise PplkitError(f"{source} has no {role} array (looked for {', '.join(PT_KEYS[role])}; found {', '.join(sorted(arrays))})",
                      "name the arrays human_indices, human_indices_2 and human_labels")


def _pt_arrays(source: Path) -> dict[str, np.ndarray]:
    """The arrays of a PT label set: one ``.npz``, or a folder of ``.npy`` files named after their role."""
    if source.is_dir():
        files = sorted(source.iterdir())
        others = [p.name for p in files if p.is_file() and p.suffix not in (".npy", ".npz", ".json", ".txt", ".md")]
        npy = [p for p in files if p.suffix == ".npy"]
        if not npy:
            hint = f" (found {', '.join(others[:3])}: pickles?)" if others else ""
            raise PplkitError(f"{source} holds no .npy files{hint}",
                              "convert Preference Transformer's pickles to .npy first (docs/HUMAN.md, \"Importing\")")
        arrays: dict[str, np.ndarray] = {}
        for p in npy:
            stem = p.stem.lower()
            role = ("second" if "indices_2" in stem else "first" if "indices" in stem else
                    "label" if "label" in stem else None)
            if role is None:
                continue
            key = PT_KEYS[role][0]
            if key in arrays:
                raise PplkitError(f"{source} has two {role} files ({p.name} and another)", "keep one label set per folder")
            arrays[key] = _load_npy(p)
        return arrays
    if source.suffix == ".npz":
        try:
            with np.load(source, allow_pickle=False) as z:
                return {k: z[k] for k in z.files}
        except ValueError as exc:
            raise PplkitError(f"{source} holds Python objects, which pplkit does not unpickle ({exc})",
                              "save plain numeric arrays with np.savez") from exc
        except (OSError, zipfile.BadZipFile) as exc:
            raise PplkitError(f"{source} is not a numpy .npz file ({exc})", "pass the .npz or a folder of .npy files") from exc
    raise PplkitError(f"{source} is neither a folder of .npy files nor an .npz",
                      "convert Preference Transformer's pickles to .npy first (docs/HUMAN.md, \"Importing\")")


def _as_rows(values: np.ndarray, what: str, source: Path) -> np.ndarray:
    values = np.asarray(values)
    if values.ndim != 1 or values.dtype.kind not in "iuf":
        raise PplkitError(f"{source}: {what} is not a 1-D array of step rows (shape {values.shape}, dtype {values.dtype})")
    if values.dtype.kind == "f" and not np.all(np.isfinite(values) & (values == np.round(values))):
        raise PplkitError(f"{source}: {what} holds values that are not whole step rows")
    return values.astype(np.int64)


def _pt_choices(labels: np.ndarray, source: Path) -> list[str]:
    labels = np.asarray(labels)
    if labels.ndim == 2 and labels.shape[1] == 2:  # one-hot: [1, 0] first better, [0, 1] second, [0.5, 0.5] equal
        out = []
        for i, row in enumerate(labels.astype(np.float64)):
            match = {(1.0, 0.0): "a", (0.0, 1.0): "b", (0.5, 0.5): "equal"}.get((float(row[0]), float(row[1])))
            if match is None:
                raise PplkitError(f"{source}: label {i} is {row.tolist()}, not [1, 0], [0, 1] or [0.5, 0.5]")
            out.append(match)
        return out
    if labels.ndim != 1 or labels.dtype.kind not in "iuf":
        raise PplkitError(f"{source}: the labels are not a 1-D numeric array (shape {labels.shape})",
                          "PT labels are 0 (first better), 1 (second better) or -1 (equal)")
    out = []
    for i, v in enumerate(labels.tolist()):
        choice = PT_CHOICE.get(int(v)) if float(v) == int(v) else None
        if choice is None:
            raise PplkitError(f"{source}: label {i} is {v!r}, an unknown label",
                              "PT labels are 0 (first better), 1 (second better) or -1 (equal)")
        out.append(choice)
    return out


def read_pt(source: Path | str, query_length: int | None, annotator: str | None = None) -> RawLabels:
    """A Preference Transformer label set: a folder of ``.npy`` files or one ``.npz`` (never a pickle)."""
    source = Path(source)
    arrays = _pt_arrays(source)
    first = _as_rows(_pick(arrays, "first", source), "the first segments' indices", source)
    second = _as_rows(_pick(arrays, "second", source), "the second segments' indices", source)
    choices = _pt_choices(_pick(arrays, "label", source), source)
    stored = None
    for key in ("query_length", "query_len", "len_query"):
        if key in arrays:
            stored = int(np.asarray(arrays[key]).reshape(-1)[0])
    if query_length is None:
        query_length = stored
    if query_length is None:
        raise PplkitError(f"{source} does not say its segment length", "pass --query-length (PT's --query_len, e.g. 25 or 100)")
    if stored is not None and stored != query_length:
        raise PplkitError(f"--query-length {query_length} differs from the {stored} stored in {source}",
                          f"pass --query-length {stored} or leave it out")
    if not (len(first) == len(second) == len(choices)):
        raise PplkitError(f"{source}: {len(first)} first indices, {len(second)} second indices and {len(choices)} labels",
                          "the three arrays must have one entry per query")
    n = len(choices)
    who = annotator or "pt"
    return RawLabels(choices, [who] * n, [f"query {i}" for i in range(n)], length=np.full(n, query_length, np.int64),
                     step_a=first, step_b=second, info={"queries": n, "query_length": int(query_length)})


def _read_text(source: Path, name: str) -> tuple[str, Path]:
    """The text of ``name`` inside a folder / zip ``source``, or of ``source`` itself."""
    if source.is_dir():
        path = source / name
        if not path.is_file():
            raise PplkitError(f"{source} has no {name}", "pass the folder of Uni-RLHF's export (label.csv, meta_data.json)")
        return _bounded_read(path), path
    if source.suffix == ".zip":
        try:
            with zipfile.ZipFile(source) as z:
                members = [m for m in z.infolist() if Path(m.filename).name == name]
                if not members:
                    raise PplkitError(f"{source} has no {name}", "pass the .zip Uni-RLHF's export_label wrote")
                if members[0].file_size > MAX_CSV_BYTES:
                    raise PplkitError(f"{source}: {name} is larger than {MAX_CSV_BYTES >> 20} MiB")
                return z.read(members[0]).decode("utf-8-sig"), source / name
        except zipfile.BadZipFile as exc:
            raise PplkitError(f"{source} is not a zip file ({exc})") from exc
    return _bounded_read(source), source


def _bounded_read(path: Path) -> str:
    try:
        if path.stat().st_size > MAX_CSV_BYTES:
            raise PplkitError(f"{path} is larger than {MAX_CSV_BYTES >> 20} MiB", "split it into several imports")
        return path.read_text(encoding="utf-8-sig")
    except FileNotFoundError as exc:
        raise PplkitError(f"{path} does not exist") from exc
    except UnicodeDecodeError as exc:
        raise PplkitError(f"{path} is not UTF-8 text ({exc.reason})", "pass a CSV file") from exc


def _rows(text: str, path: Path, required: tuple[str, ...] = ()) -> tuple[list[str], list[dict[str, str]]]:
    reader = csv.DictReader(io.StringIO(text))
    fields = [f.strip() for f in (reader.fieldnames or [])]
    if not fields:
        raise PplkitError(f"{path} is empty", "a CSV with a header line")
    reader.fieldnames = fields
    missing = [c for c in required if c not in fields]
    if missing:
        raise PplkitError(f"{path} lacks the column(s) {', '.join(missing)} (it has {', '.join(fields)})")
    rows = [{k: (v or "").strip() if isinstance(v, str) else "" for k, v in row.items() if k is not None} for row in reader]
    return fields, rows


def _int(value: str, what: str) -> int:
    try:
        f = float(value)
    except ValueError:
        raise PplkitError(f"{what} is {value!r}, not a number") from None
    if not math.isfinite(f) or f != int(f):
        raise PplkitError(f"{what} is {value!r}, not a whole number")
    return int(f)


def _uni_rlhf_label(text: str, where: str) -> list[tuple[str, str]]:
    """(annotator id, choice) of one ``label`` cell: ``{'1': {'0': 2}}``, or a bare option ``2``."""
    text = text.strip()
    try:
        bare = int(text)
    except ValueError:
        bare = None
    if bare is not None:
        parsed: Any = {"": {"0": bare}}
    else:
        try:  # the platform writes Python's repr of a JSON object; its own converter reads it this way
            parsed = json.loads(text.replace("'", '"'))
        except json.JSONDecodeError as exc:
            raise PplkitError(f"{where}: label {text!r} is not an object {{annotator: {{question: option}}}}") from exc
    if not isinstance(parsed, dict):
        raise PplkitError(f"{where}: label {text!r} is not an object {{annotator: {{question: option}}}}")
    out = []
    for who, answer in parsed.items():
        if isinstance(answer, dict):
            if len(answer) != 1:
                raise PplkitError(f"{where}: annotator {who!r} answered {len(answer)} questions",
                                  "only comparative feedback (one question: which segment is better) is a preference")
            (option,) = answer.values()
        else:
            option = answer
        try:
            choice = UNI_RLHF_CHOICE.get(int(option)) if float(option) == int(option) else None
        except (TypeError, ValueError):
            choice = None
        if choice is None:
            raise PplkitError(f"{where}: option {option!r} of annotator {who!r} is an unknown label",
                              "comparative options are 0 (left better), 1 (equal) or 2 (right better)")
        out.append((str(who), choice))
    return out


def read_uni_rlhf(source: Path | str, query_length: int | None = None, annotator: str | None = None) -> RawLabels:
    """Uni-RLHF's comparative annotations: ``label.csv`` (a file, its folder or the export ``.zip``)."""
    source = Path(source)
    text, path = _read_text(source, "label.csv")
    meta: dict[str, Any] = {}
    if source.is_dir() or source.suffix == ".zip":
        try:
            meta_text, _ = _read_text(source, "meta_data.json")
            meta = json.loads(meta_text)
        except PplkitError:
            meta = {}
        except json.JSONDecodeError as exc:
            raise PplkitError(f"{source}: meta_data.json is not JSON ({exc})") from exc
    feedback = str(meta.get("feedback_type", "comparative") or "comparative")
    if feedback != "comparative":
        raise PplkitError(f"{source} holds {feedback} feedback", "only comparative feedback (which segment is better) imports")
    _, rows = _rows(text, path, ("start_indices_1", "end_indices_1", "start_indices_2", "end_indices_2", "label"))
    choice, who, where, step_a, step_b, length = [], [], [], [], [], []
    unlabelled = 0
    for i, row in enumerate(rows, start=2):
        at = f"{path} line {i}"
        if row.get("feedback_type") and row["feedback_type"] != "comparative":
            raise PplkitError(f"{at} holds {row['feedback_type']} feedback", "only comparative feedback imports")
        if not row["label"] or row["label"] in ("{}", "None"):
            unlabelled += 1
            continue
        s1, e1 = _int(row["start_indices_1"], f"{at}: start_indices_1"), _int(row["end_indices_1"], f"{at}: end_indices_1")
        s2, e2 = _int(row["start_indices_2"], f"{at}: start_indices_2"), _int(row["end_indices_2"], f"{at}: end_indices_2")
        if e1 - s1 != e2 - s2 or e1 <= s1:
            raise PplkitError(f"{at}: the segments have lengths {e1 - s1} and {e2 - s2}",
                              "both segments of a query span the project's query_length steps")
        answered = _uni_rlhf_label(row["label"], at)
        for user, c in answered:
            # the export names one annotator per row (annotator_name): it is that row's only rater's name
            name = row.get("annotator_name") if len(answered) == 1 else None
            choice.append(c)
            who.append(annotator or name or (f"uni-rlhf:{user}" if user else "uni-rlhf"))
            where.append(at)
            step_a.append(s1)
            step_b.append(s2)
            length.append(e1 - s1)
    stored = meta.get("query_length")
    lengths = sorted(set(length))
    if query_length is not None and lengths and lengths != [query_length]:
        raise PplkitError(f"--query-length {query_length} differs from the segments' length {lengths[0]} in {path}",
                          f"pass --query-length {lengths[0]} or leave it out")
    if stored is not None and lengths and lengths != [int(stored)]:
        raise PplkitError(f"{path}: segments of {lengths[0]} steps, but meta_data.json says query_length {stored}",
                          "the export is inconsistent; re-export it")
    return RawLabels(choice, who, where, length=np.asarray(length, np.int64), step_a=np.asarray(step_a, np.int64),
                     step_b=np.asarray(step_b, np.int64),
                     info={"queries": len(rows), "unlabelled": unlabelled, "feedback_type": feedback,
                           "project": meta.get("project_name"), "environment": meta.get("environment_name")})


CSV_LAYOUTS = {"segments": ("episode_a", "start_a", "episode_b", "start_b", "length"),
               "steps": ("step_a", "step_b", "length"), "pair": ("pair",)}


def read_csv(source: Path | str, annotator: str | None = None) -> RawLabels:
    """A plain CSV: ``label`` plus the pair as segments, step rows or a ``pair`` row (see the module docstring)."""
    source = Path(source)
    fields, rows = _rows(_bounded_read(source), source, ("label",))
    layouts = [name for name, cols in CSV_LAYOUTS.items() if all(c in fields for c in cols)]
    if len(layouts) != 1:
        found = "none" if not layouts else " and ".join(layouts)
        raise PplkitError(f"{source}: the pair columns match {found} of the layouts",
                          "give either episode_a,start_a,episode_b,start_b,length or step_a,step_b,length or pair")
    layout = layouts[0]
    cols: dict[str, list[int]] = {c: [] for c in CSV_LAYOUTS[layout]}
    choice: list[str] = []
    who: list[str] = []
    where: list[str] = []
    wall: list[float] = []
    resp: list[float] = []
    for i, row in enumerate(rows, start=2):
        at = f"{source} line {i}"
        value = row["label"].strip().lower()
        if value not in CSV_CHOICE:
            raise PplkitError(f"{at}: label {row['label']!r} is an unknown label", "use a, b, equal, unsure or 1, 0, 0.5")
        choice.append(CSV_CHOICE[value])
        for c in cols:
            cols[c].append(_int(row[c], f"{at}: {c}"))
        who.append(annotator or row.get("annotator") or "csv")
        where.append(at)
        for out, key in ((wall, "wall_time"), (resp, "response_seconds")):
            text = row.get(key, "")
            try:
                out.append(float(text) if text else math.nan)
            except ValueError:
                raise PplkitError(f"{at}: {key} is {text!r}, not a number") from None
    arr = {c: np.asarray(v, dtype=np.int64) for c, v in cols.items()}
    raw = RawLabels(choice, who, where, wall_time=np.asarray(wall, np.float64), response_seconds=np.asarray(resp, np.float64),
                    info={"rows": len(rows), "layout": layout})
    if layout == "segments":
        raw.episode_a, raw.start_a, raw.episode_b, raw.start_b = arr["episode_a"], arr["start_a"], arr["episode_b"], arr["start_b"]
        raw.length = arr["length"]
    elif layout == "steps":
        raw.step_a, raw.step_b, raw.length = arr["step_a"], arr["step_b"], arr["length"]
    else:
        raw.pair = arr["pair"]
    return raw


# ---------------------------------------------------------------------------- matching


def locate(step: np.ndarray, length: np.ndarray, offset: np.ndarray, episode_length: np.ndarray,
           where: list[str], side: str) -> tuple[np.ndarray, np.ndarray]:
    """(episode, start) of segments from step rows ``step (n,)`` of ``length (n,)`` steps; raises if one does not fit.

    ``offset``/``episode_length (E,)`` lay the episodes out back to back; a segment must start
    inside the data and end inside the episode it starts in.
    """
    step = np.asarray(step, np.int64)
    length = np.asarray(length, np.int64)
    T = int(offset[-1] + episode_length[-1]) if len(offset) else 0
    bad = np.flatnonzero((step < 0) | (step >= T))
    if bad.size:
        i = int(bad[0])
        raise PplkitError(f"{where[i]}: segment {side} starts at step row {int(step[i])}, outside the data (rows 0..{T - 1})",
                          "the labels refer to another dataset, or to steps this rollouts file does not hold")
    episode = np.searchsorted(offset, step, side="right") - 1
    start = step - offset[episode]
    over = np.flatnonzero(start + length > episode_length[episode])
    if over.size:
        i = int(over[0])
        e = int(episode[i])
        raise PplkitError(f"{where[i]}: segment {side} (rows {int(step[i])}..{int(step[i] + length[i] - 1)}) crosses the end "
                          f"of episode {e} (rows {int(offset[e])}..{int(offset[e] + episode_length[e] - 1)})",
                          "segments lie inside one episode: check the query length and that the rows count the same steps")
    return episode, start


def _check_segments(episode: np.ndarray, start: np.ndarray, length: np.ndarray, episode_length: np.ndarray,
                    where: list[str], side: str) -> None:
    E = len(episode_length)
    for i in range(len(episode)):
        e, s, n = int(episode[i]), int(start[i]), int(length[i])
        if not 0 <= e < E:
            raise PplkitError(f"{where[i]}: segment {side} is in episode {e}, outside the data (episodes 0..{E - 1})")
        if s < 0 or s + n > int(episode_length[e]):
            raise PplkitError(f"{where[i]}: segment {side} (steps {s}..{s + n - 1}) crosses the end of episode {e} "
                              f"({int(episode_length[e])} steps)", "segments lie inside one episode")


def match_to_rollouts(raw: RawLabels, offset: np.ndarray, episode_length: np.ndarray, source: str,
                      labels: Labels | None = None) -> list[Answer]:
    """The :class:`Answer` of each raw answer, its segments checked against the episodes ``offset``/``episode_length``."""
    n = raw.n
    if n == 0:
        raise PplkitError("the label set holds no answers", "import a file with at least one labelled query")
    if raw.pair is not None:
        if labels is None:
            raise PplkitError("the CSV names pairs by their row (column pair), but no labels file was given",
                              "pass --labels LABELS.h5, the labels file whose pairs/* rows the column counts")
        M = labels.n_pairs
        bad = np.flatnonzero((raw.pair < 0) | (raw.pair >= M))
        if bad.size:
            i = int(bad[0])
            raise PplkitError(f"{raw.where[i]}: pair {int(raw.pair[i])} is not a row of the labels' pairs (0..{M - 1})")
        a_rows, b_rows = labels.pair_a[raw.pair], labels.pair_b[raw.pair]
        ep_a, st_a = labels.segment_episode[a_rows], labels.segment_start[a_rows]
        ep_b, st_b = labels.segment_episode[b_rows], labels.segment_start[b_rows]
        len_a, len_b = labels.segment_length[a_rows], labels.segment_length[b_rows]
    else:
        assert raw.length is not None
        bad = np.flatnonzero(raw.length < 1)
        if bad.size:
            i = int(bad[0])
            raise PplkitError(f"{raw.where[i]}: length {int(raw.length[i])} is not a segment length", "lengths are ≥ 1 step")
        len_a = len_b = raw.length
        if raw.step_a is not None:
            assert raw.step_b is not None
            ep_a, st_a = locate(raw.step_a, raw.length, offset, episode_length, raw.where, "a")
            ep_b, st_b = locate(raw.step_b, raw.length, offset, episode_length, raw.where, "b")
        else:
            ep_a, st_a, ep_b, st_b = raw.episode_a, raw.start_a, raw.episode_b, raw.start_b
    for side, e, s, ln in (("a", ep_a, st_a, len_a), ("b", ep_b, st_b, len_b)):
        _check_segments(np.asarray(e), np.asarray(s), np.asarray(ln), episode_length, raw.where, side)
    lengths = sorted({int(x) for x in np.concatenate([np.asarray(len_a), np.asarray(len_b)])})
    if len(lengths) > 1:
        first = next(i for i in range(n) if int(len_a[i]) != lengths[0] or int(len_b[i]) != lengths[0])
        raise PplkitError(f"{raw.where[first]}: segments of {len(lengths)} lengths ({', '.join(map(str, lengths))} steps)",
                          "a labels file holds segments of one length: import each length on its own")
    wall = raw.wall_time if raw.wall_time is not None else np.full(n, np.nan)
    resp = raw.response_seconds if raw.response_seconds is not None else np.full(n, np.nan)
    out = []
    for i in range(n):
        a = Segment(int(ep_a[i]), int(st_a[i]), int(len_a[i]))
        b = Segment(int(ep_b[i]), int(st_b[i]), int(len_b[i]))
        if a == b:
            raise PplkitError(f"{raw.where[i]}: both segments are {a.key}", "a pair compares two different segments")
        out.append(Answer(a, b, raw.choice[i], raw.annotator[i], float(wall[i]), float(resp[i]), pair_key(a, b), source))
    return out


def read_format(fmt: str, source: Path | str, *, query_length: int | None = None, annotator: str | None = None) -> RawLabels:
    """Read ``source`` in format ``fmt`` (:data:`FORMATS`) into :class:`RawLabels`."""
    if fmt == "pt":
        return read_pt(source, query_length, annotator)
    if fmt == "uni-rlhf":
        return read_uni_rlhf(source, query_length, annotator)
    if fmt == "csv":
        if query_length is not None:
            raise PplkitError("--query-length does not apply to csv (its rows give the length)", "drop --query-length")
        return read_csv(source, annotator)
    raise PplkitError(f"unknown format {fmt!r}", f"use one of {', '.join(FORMATS)}")


def import_labels(fmt: str, source: Path | str, rollouts: Path | str, out: Path | str, *, annotator: str | None = None,
                  query_length: int | None = None, labels: Path | str | None = None,
                  command: str | None = None) -> dict[str, Any]:
    """Import the label set ``source`` of format ``fmt`` about ``rollouts`` into the human-labels file ``out``.

    ``labels``: a pplkit labels file of the same rollouts; the CSV's ``pair`` column counts its
    rows, and its score models are copied onto the imported segments when it has them all.
    Returns a summary: answers, annotators, choices, segment length, the reader's ``info``.
    """
    if query_length is not None and query_length < 1:
        raise PplkitError(f"--query-length {query_length} must be at least 1", "pass PT's --query_len, e.g. 25")
    source, rollouts, out = Path(source), Path(rollouts), Path(out)
    if not source.exists():
        raise PplkitError(f"{source} does not exist", "pass the label set to import")
    refuse_overlap({"--out": out}, {"the label set it imports": source, "the rollouts file": rollouts,
                                    "the labels file": labels})
    raw = read_format(fmt, source, query_length=query_length, annotator=annotator)
    r = read_rollouts(rollouts, lazy=True)
    try:
        offset = np.asarray(r.episode_offset, dtype=np.int64)
        episode_length = np.asarray(r.episode_length, dtype=np.int64)
        digest = str(r.attrs.get("content_sha256", ""))
    finally:
        r.close()
    scores_from = None
    if labels is not None:
        scores_from = read_labels(labels)
        theirs = str(scores_from.provenance.get("rollouts", {}).get("content_sha256", ""))
        if theirs and digest and theirs != digest:
            raise PplkitError(f"{labels} labels another rollouts file (content {theirs[:12]}…, {rollouts} is {digest[:12]}…)",
                              "pass the labels file made from --rollouts")
    answers = match_to_rollouts(raw, offset, episode_length, SOURCE_OF_FORMAT[fmt], scores_from)
    copy_scores = scores_from
    if scores_from is not None:
        known = {(int(e), int(s), int(n)) for e, s, n in
                 zip(scores_from.segment_episode, scores_from.segment_start, scores_from.segment_length)}
        if any((x.a.episode, x.a.start, x.a.length) not in known or (x.b.episode, x.b.start, x.b.length) not in known
               for x in answers):
            copy_scores = None  # segments the labels file lacks: the writer computes reward instead
    summary = {"format": fmt, "source": str(source), "answers": len(answers),
               "annotators": sorted({x.annotator for x in answers}),
               "choices": {c: sum(x.choice == c for x in answers) for c in ("a", "b", "equal", "unsure")},
               "segment_length": answers[0].a.length, "reader": raw.info,
               "scores_from": None if copy_scores is None else str(labels)}
    write_human_labels(out, rollouts, answers, provenance={"import": summary}, scores_from=copy_scores, command=command)
    return summary


__all__ = ["FORMATS", "RawLabels", "import_labels", "locate", "match_to_rollouts", "read_csv", "read_format", "read_pt",
           "read_uni_rlhf"]
