"""The policy zoo: ``DIR/zoo.json`` lists every kept SAC checkpoint of an oracle run.

Each :class:`ZooEntry` is one behaviour policy (a milestone checkpoint, e.g. the one whose
confirmed success is nearest 50%) or the oracle (the best confirmed checkpoint). Paths are relative to the zoo
folder, so a zoo can be moved or shipped as a folder; a path that is absolute, has a ``..``
or resolves (symlinks included) outside the folder is refused, and every field of an entry
must have its declared JSON type. A checkpoint's sha256 is checked before it is read, and
it is read without unpickling (:mod:`pplkit.oracle.checkpoint`).
"""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path
from typing import Any

from pplkit.envs import EnvDescription
from pplkit.errors import PplkitError
from pplkit.options import option, option_fields, options_from_mapping
from pplkit.storage.atomic import atomic_output
from pplkit.storage.checksums import file_sha256
from pplkit.storage.paths import check_relative, confined

ZOO_FILE = "zoo.json"
ZOO_FORMAT = 1
ROLES = ("milestone", "oracle")
METRICS = ("success_rate", "mean_return")


@dataclasses.dataclass(frozen=True)
class ZooHeader:
    """The numbers at the top of zoo.json, with their ranges (entries: :class:`ZooEntry`; env:
    :class:`pplkit.envs.EnvDescription`; config: :class:`pplkit.oracle.config.TrainConfig`'s ``net``)."""

    format: int = option(help="Version of the zoo.json layout.", low=1, high=1,
                         hint="this pplkit reads zoo.json format 1: re-create the zoo with this pplkit, or upgrade it")
    seed: int = option(0, seed=True, help="Seed of the training run.")


def _no_constant(word: str) -> Any:
    """JSON's non-standard NaN, Infinity and -Infinity (Python's json reads them): refused where zoo.json is read."""
    raise ValueError(f"{word} is not a finite number (zoo.json holds finite numbers only)")


def _finite_float(text: str) -> float:
    value = float(text)
    if not math.isfinite(value):  # 1e999 reads as inf
        raise ValueError(f"{text} is not a finite number (zoo.json holds finite numbers only)")
    return value
# JSON types of the annotations ZooEntry uses; a field with another annotation is not checked
_JSON_TYPES: dict[str, tuple[type, ...]] = {"str": (str,), "int": (int,), "float": (int, float), "bool": (bool,)}
_TYPE_NAMES = {"str": "a string", "int": "an integer", "float": "a number", "bool": "true or false"}


def _check_type(entry_id: Any, name: str, annotation: Any, value: Any) -> None:
    """Raise TypeError unless ``value`` has the JSON type of the field annotation (``int``, ``float | None``, …)."""
    parts = [p.strip() for p in str(annotation).split("|")]
    if any(p not in _JSON_TYPES and p != "None" for p in parts):
        return
    if value is None and "None" in parts:
        return
    for p in parts:
        if p != "None" and isinstance(value, _JSON_TYPES[p]) and (p == "bool" or not isinstance(value, bool)):
            return
    wanted = " or ".join(_TYPE_NAMES.get(p, "null") for p in parts)
    raise TypeError(f"entry {entry_id!r}: {name} must be {wanted}, got {type(value).__name__} {value!r:.60}")


def check_relative_path(rel: str, what: str = "checkpoint path") -> None:
    """Raise ValueError unless ``rel`` is a plain relative path (no root, drive, ``~``, ``..``, backslash or NUL)."""
    try:
        check_relative(rel, what, ZOO_FILE, "the zoo folder")
    except PplkitError as exc:
        raise ValueError(exc.what) from None


def path_in_zoo(folder: Path, rel: str) -> Path:
    """``folder/rel`` resolved; :class:`PplkitError` if ``rel`` is unsafe or resolves (symlinks too) outside ``folder``."""
    return confined(folder, rel, "checkpoint path", f"zoo {folder}", "the zoo folder")


def zoo_inputs(source: Path | str | None) -> list[Path]:
    """What a command given ``source`` (a zoo folder, its zoo.json, or a bare checkpoint; ``None``) reads.

    For a zoo: :func:`zoo_files` (its folder alone if zoo.json cannot be read); for a
    checkpoint: that file, and the zoo it sits in (its folder or the one above holds a
    zoo.json), which an output must not damage either. Outputs are checked against these
    (:func:`pplkit.storage.paths.refuse_overlap`).
    """
    if source is None:
        return []
    source = Path(source)
    folder = source if source.is_dir() else source.parent if source.name == ZOO_FILE else None
    if folder is None:
        around = [p for p in (source.parent, source.parent.parent) if (p / ZOO_FILE).is_file()]
        return [source, *(zoo_inputs(around[0]) if around else [])]
    try:
        return zoo_files(load_zoo(folder))
    except PplkitError:
        return [folder, source]


def zoo_files(zoo: Zoo) -> list[Path]:
    """What a command that reads ``zoo`` reads: its folder, zoo.json and every file zoo.json names (resolved)."""
    files = [zoo.folder, zoo.folder / ZOO_FILE]
    for entry in zoo.entries:
        try:
            files.append(path_in_zoo(zoo.folder, entry.path))
        except PplkitError:
            continue  # refused when it is read
    return files


@dataclasses.dataclass(frozen=True)
class ZooEntry:
    """One kept checkpoint.

    Attributes:
        id: stable id, e.g. ``sac-step12000-sr0.50`` (``sac-step100000-oracle`` for the oracle).
        kind: behaviour-policy kind of the checkpoint (``sac``).
        path: checkpoint zip, relative to the zoo folder.
        sha256: SHA-256 of the zip.
        train_step: environment steps trained when saved.
        success_rate: measured success rate (or mean return for envs without success).
        success_episodes: episodes that measurement used.
        role: ``milestone`` or ``oracle``.
        milestone: the target it was chosen for (``None`` for the oracle).
        metric: ``success_rate`` or ``mean_return``.
        within_tolerance: whether the confirmed rate is on target (within the run's
            milestone tolerance; for the oracle, at or over its bar); ``None`` where it does
            not apply (returns) or the zoo predates the rule.
        heldout_rate: success rate (or mean return) on the held-out evaluation: fresh
            episodes that played no part in choosing the checkpoint (``None`` where the zoo
            predates it). The rate to report for this policy.
        heldout_episodes: episodes of that evaluation.
        heldout_block: which held-out block it was (env seeds ``seed + 70_000 + 1_000·block + i``).
        on_target: whether the held-out rate is on target (the same test as ``within_tolerance``,
            on the held-out rate); ``None`` where there is no held-out rate.
    """

    id: str
    kind: str
    path: str
    sha256: str
    train_step: int = option(help="Environment steps trained when saved.", low=0)
    success_rate: float = option(help="Measured success rate, or mean return.")
    success_episodes: int = option(help="Episodes of the measurement.", low=0)
    role: str = option(help="milestone or oracle.", choices=ROLES)
    milestone: float | None = option(None, help="The target it was chosen for: a success rate, or a return.")
    metric: str = option("success_rate", choices=METRICS, help="success_rate or mean_return.")
    within_tolerance: bool | None = None
    heldout_rate: float | None = option(None, help="Held-out success rate, or mean return.")
    heldout_episodes: int = option(0, help="Episodes of the held-out measurement.", low=0)
    heldout_block: int | None = option(None, help="Held-out block of that measurement.", low=0)
    on_target: bool | None = None

    def to_dict(self) -> dict[str, Any]:
        """JSON form."""
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> ZooEntry:
        """Parse one entry of zoo.json: unknown keys are ignored, known ones must have their type."""
        if not isinstance(data, dict):
            raise TypeError(f"an entry must be a JSON object, got {type(data).__name__}")
        types = {f.name: f.type for f in dataclasses.fields(cls)}
        data = {k: v for k, v in data.items() if k in types}
        for name, value in data.items():
            _check_type(data.get("id"), name, types[name], value)
        if "path" in data:
            check_relative_path(data["path"])
        entry = cls(**data)
        for field in option_fields(cls):  # the declared ranges; a success rate (and its target) is a fraction
            value = getattr(entry, field.name)
            why = field.info.problem(value)
            if why is None and field.name in ("success_rate", "milestone", "heldout_rate") and entry.metric == "success_rate" \
                    and value is not None and not 0 <= value <= 1:
                why = f"must be in [0, 1] (metric success_rate), got {value:g}"
            if why is not None:
                raise ValueError(f"entry {entry.id!r}: {field.name} {why}")
        return entry


@dataclasses.dataclass
class Zoo:
    """A zoo folder: its entries, the env they were trained on, and run metadata."""

    folder: Path
    entries: list[ZooEntry]
    env: EnvDescription
    seed: int
    meta: dict[str, Any] = dataclasses.field(default_factory=dict)

    def ids(self) -> list[str]:
        """Ids of all entries."""
        return [e.id for e in self.entries]

    @property
    def oracle(self) -> ZooEntry:
        """The oracle entry (the best confirmed checkpoint; the final model for return metrics)."""
        for e in self.entries:
            if e.role == "oracle":
                return e
        raise PplkitError(f"zoo {self.folder} has no oracle entry", "finish the training run, or pass a checkpoint zip")

    def get(self, key: str) -> ZooEntry:
        """Entry by id, or by alias: ``oracle`` or a milestone such as ``0.5`` / ``sr0.50``."""
        for e in self.entries:
            if e.id == key:
                return e
        if key == "oracle":
            return self.oracle
        alias = key[2:] if key.startswith("sr") else key
        try:
            value = float(alias)
        except ValueError:
            value = None
        if value is not None:
            for e in self.entries:
                if e.milestone is not None and abs(e.milestone - value) < 1e-9:
                    return e
        raise PplkitError(f"no policy {key!r} in zoo {self.folder}", f"known: {', '.join(self.ids())} (or 'oracle')")

    def checkpoint_path(self, entry: ZooEntry, verify: bool = True) -> Path:
        """Absolute path of an entry's zip; checks it stays inside the zoo, exists and (``verify``) its sha256."""
        path = path_in_zoo(self.folder, entry.path)
        if not path.is_file():
            raise PplkitError(f"checkpoint {path} of policy {entry.id!r} is missing", "restore the zoo folder")
        if verify:
            digest = file_sha256(path)
            if digest != entry.sha256:
                raise PplkitError(
                    f"checkpoint {path} has sha256 {digest[:16]}…, zoo.json says {entry.sha256[:16]}…",
                    "the file changed after training; restore it or re-run pplkit oracle train",
                )
        return path

    def to_dict(self) -> dict[str, Any]:
        """JSON form of zoo.json."""
        return {
            "format": ZOO_FORMAT,
            "env": self.env.to_dict(),
            "seed": self.seed,
            "entries": [e.to_dict() for e in self.entries],
            **{k: v for k, v in self.meta.items() if k not in ("format", "env", "seed", "entries")},
        }


def off_target(zoo: Zoo, keys: list[str]) -> list[str]:
    """One warning per zoo policy among ``keys`` whose confirmed success missed its target (``within_tolerance`` false)."""
    out = []
    for key in keys:
        if key in ("random", "scripted"):
            continue
        e = zoo.get(key)
        target = "the oracle bar" if e.role == "oracle" else f"its target {e.milestone:g}"
        if e.on_target is False and e.heldout_rate is not None:  # the held-out rate decides where there is one
            out.append(f"policy {e.id} succeeds {e.heldout_rate:.2f} over {e.heldout_episodes} held-out episodes, "
                       f"off {target} (zoo {zoo.folder})")
        elif e.on_target is None and e.within_tolerance is False:
            out.append(f"policy {e.id} succeeds {e.success_rate:.2f} over {e.success_episodes} episodes, off {target} "
                       f"(zoo {zoo.folder})")
    return out


def load_zoo(folder: Path | str) -> Zoo:
    """Read ``folder/zoo.json``; raises :class:`PplkitError` naming what is wrong."""
    folder = Path(folder)
    path = folder / ZOO_FILE if folder.is_dir() else folder
    if path.name != ZOO_FILE or not path.is_file():
        raise PplkitError(f"{folder} is not a policy zoo (no {ZOO_FILE})", "pass the --out folder of pplkit oracle train")
    try:
        data = json.loads(path.read_text(), parse_constant=_no_constant, parse_float=_finite_float)
        if not isinstance(data, dict) or not isinstance(data.get("entries"), list):
            raise TypeError("zoo.json must be an object with a list of entries")
        header = ZooHeader(**options_from_mapping(ZooHeader, {k: data.get(k) for k in ("format", "seed")}, str(path)))
        if "format" not in data:
            raise KeyError("format")
        entries = [ZooEntry.from_dict(e) for e in data["entries"]]
        if not isinstance(data.get("env"), dict):
            raise TypeError("env must be a JSON object")
        env = EnvDescription.from_dict(data["env"], where=f"env of {path}")
        config = data.get("config")
        if isinstance(config, dict) and "net" in config:  # the layer sizes TrainConfig's schema allows
            from pplkit.oracle.config import TrainConfig

            options_from_mapping(TrainConfig, {"net": config["net"]}, f"config of {path}")
        seed = header.seed
    except (ValueError, KeyError, TypeError, RecursionError) as exc:
        raise PplkitError(f"{path} is malformed ({type(exc).__name__}: {exc})", "re-create it with pplkit oracle train") from exc
    meta = {k: v for k, v in data.items() if k not in ("entries", "env", "seed")}
    return Zoo(folder=path.parent, entries=entries, env=env, seed=seed, meta=meta)


def write_zoo(zoo: Zoo) -> Path:
    """Write ``zoo.json`` atomically into the zoo folder."""
    path = zoo.folder / ZOO_FILE
    with atomic_output(path) as tmp:
        tmp.write_text(json.dumps(_finite_or_null(zoo.to_dict()), indent=2, sort_keys=True, allow_nan=False) + "\n")
    return path


def _finite_or_null(value: Any) -> Any:
    """``value`` with every NaN or ±inf float written as null ("not measured"): zoo.json holds finite numbers only,
    as :func:`load_zoo` requires (a refit's TD error over no held-out transition is such a NaN)."""
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, dict):
        return {k: _finite_or_null(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_finite_or_null(v) for v in value]
    return value


def refit_summary(record: dict[str, Any]) -> dict[str, Any]:
    """The short form of a ``refit`` record that labels carry in their provenance (parent, rollouts, steps, TD errors)."""
    td_value, parent_value = record.get("td_error"), record.get("parent")
    td: dict[str, Any] = td_value if isinstance(td_value, dict) else {}
    parent: dict[str, Any] = parent_value if isinstance(parent_value, dict) else {}
    return {
        "parent_zoo_sha256": parent.get("zoo_sha256"),
        "parent_oracle_sha256": parent.get("oracle_sha256"),
        "rollouts_content_sha256": [r.get("content_sha256") for r in record.get("rollouts", []) if isinstance(r, dict)],
        "steps": record.get("steps"),
        "batch_size": record.get("batch_size"),
        "online_share": record.get("online_share"),
        "seed": record.get("seed"),
        "td_error": {name: {"before": v.get("before"), "after": v.get("after")} for name, v in td.items()
                     if isinstance(v, dict) and "before" in v},
    }


