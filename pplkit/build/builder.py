"""``pplkit build``: run oracle → record → (refit) → label → (images) → export from one recipe, incrementally.

Each stage's output is keyed by the stage's options and the checksums of its inputs (the
zoo.json of the oracle, the ``content_sha256`` of the rollouts and labels files). The keys
are kept in ``OUT/build.json``: a re-run skips every stage whose key and outputs are
unchanged, a changed option re-runs that stage and, since their inputs then change, the
stages after it. A killed build resumes: finished stages are skipped, a killed recording
continues from its journal, a killed training from its last checkpoint.

Scale-out: with an ``executor`` (:mod:`pplkit.executor`, ``pplkit build --ray``,
docs/RAY.md) the oracle training, the recording (chunks of episodes) and the critic pass
(chunks of batches) run as its units, and :func:`build_many` builds several recipes side
by side. This process still writes every file, and they are the files of a local build.

Layout of ``OUT`` (default ``builds/<recipe name>``)::

    zoo/            the trained policy zoo (only when the recipe trains one)
    rollouts.h5     pplkit record
    refit-zoo/      pplkit oracle refit of the zoo on rollouts.h5 (only with a recipe's [refit]; labels and exports use it)
    labels.h5       pplkit label
    images.h5       pplkit render (only with a recipe's [images]; handed to the exports)
    dataset.h5      pplkit export hdf5 (and dataset.cpl.npz, dataset.pt.npz, minari/ …)
    build.json      stage keys, outputs, seconds; a failed stage's "status": "failed" and its "error"
"""

from __future__ import annotations

import concurrent.futures
import contextlib
import dataclasses
import hashlib
import json
import shutil
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from pplkit._version import __version__
from pplkit.build.recipe import Recipe, check_recipe_name
from pplkit.errors import PplkitError
from pplkit.executor import Cancelled, Executor, Unit
from pplkit.oracle.zoo import ZOO_FILE, Zoo, load_zoo, off_target, zoo_inputs
from pplkit.storage.atomic import atomic_output, output_lock, sweep_stale
from pplkit.storage.checksums import file_sha256
from pplkit.storage.h5 import open_h5, read_attr
from pplkit.storage.paths import confined, refuse_overlap

STAGES = ("oracle", "record", "refit", "label", "images", "export")
BUILD_FILE = "build.json"
REFIT_DIR = "refit-zoo"  # OUT/refit-zoo: the zoo whose oracle's critics a recipe's [refit] fitted to the rollouts


@dataclasses.dataclass
class StageReport:
    """What one stage did: ``ran`` or ``skipped`` (up to date), outputs and seconds."""

    stage: str
    status: str
    outputs: dict[str, str]
    seconds: float
    key: str


@dataclasses.dataclass
class BuildResult:
    """Outcome of :func:`build`: the output folder and one report per stage."""

    out: Path
    stages: list[StageReport]
    files: dict[str, Path]


Notify = Callable[[str], None]


def _key(stage: str, options: dict[str, Any], inputs: dict[str, str]) -> str:
    """Stage key: SHA-256 of the stage name, its options and its inputs' checksums."""
    text = json.dumps({"stage": stage, "options": options, "inputs": inputs}, sort_keys=True, default=str)
    return hashlib.sha256(text.encode()).hexdigest()


def content_checksum(path: Path) -> str | None:
    """``content_sha256`` of a pplkit file, or ``None`` where it is missing or unreadable."""
    try:
        with open_h5(path) as f:
            return read_attr(f, "content_sha256")
    except PplkitError:
        return None


def zoo_checksum(folder: Path) -> str | None:
    """SHA-256 of ``zoo.json`` (it lists every checkpoint's sha256, so it covers them)."""
    path = folder / ZOO_FILE
    return file_sha256(path) if path.is_file() else None


class BuildState:
    """``build.json``: the key and outputs of each finished stage, written atomically."""

    def __init__(self, out: Path) -> None:
        self.path = out / BUILD_FILE
        self.data: dict[str, Any] = {"stages": {}}
        if self.path.is_file():
            try:
                self.data = json.loads(self.path.read_text())
            except ValueError:
                self.data = {"stages": {}}  # unreadable: everything re-runs, nothing is trusted

    def done(self, stage: str, key: str, outputs: dict[str, str]) -> bool:
        """Whether ``stage`` finished with this key and its outputs still hold what it wrote."""
        entry = self.data["stages"].get(stage)
        if not entry or entry.get("key") != key or entry.get("status") != "done":
            return False
        return entry.get("outputs") == outputs

    def started(self, stage: str) -> str | None:
        """Key of a stage that started and did not finish (its partial work may be resumed)."""
        entry = self.data["stages"].get(stage)
        return entry.get("key") if entry and entry.get("status") in ("started", "failed") else None

    def mark(self, stage: str, key: str, status: str, outputs: dict[str, str] | None = None, seconds: float = 0.0,
             error: str | None = None) -> None:
        """Record ``stage``'s ``status``: ``started``, ``done`` (with its outputs) or ``failed`` (with the ``error``)."""
        self.data["stages"][stage] = {"key": key, "status": status, "outputs": outputs or {}, "seconds": round(seconds, 3),
                                      **({"error": error} if error is not None else {})}
        self.data["pplkit_version"] = __version__
        with atomic_output(self.path) as tmp:
            tmp.write_text(json.dumps(self.data, indent=2, sort_keys=True) + "\n")


def _default_folder(recipe: Recipe) -> Path:
    """``builds/<recipe name>``, the name confined to ``builds/`` (no ``..``, no absolute path, one folder name)."""
    check_recipe_name(recipe.name, f"[recipe] of {recipe.path}")
    confined("builds", recipe.name, "name", f"[recipe] of {recipe.path}", "the builds folder")
    return Path("builds") / recipe.name


# What a build replaces in its output folder (a trained zoo/ only when the recipe names none).
BUILD_OUTPUTS = (BUILD_FILE, "rollouts.h5", REFIT_DIR, "labels.h5", "images.h5", "dataset.h5", "dataset.cpl.npz",
                 "dataset.pt.npz", "dataset.pt_pt_labels", "minari")


def check_build_output(recipe: Recipe, out: Path) -> None:
    """Refuse an ``out`` that is or lies inside the recipe's zoo (or the recipe file), or whose outputs would replace them."""
    written = [out / name for name in BUILD_OUTPUTS] + ([out / "zoo"] if recipe.zoo_path is None else [])
    refuse_overlap({"the build output": written}, {"the recipe": recipe.path, "the recipe's zoo": zoo_inputs(recipe.zoo_path)},
                   into={"--out": out})


def _resolve_zoo(recipe: Recipe, out: Path) -> Path:
    return recipe.zoo_path if recipe.zoo_path is not None else out / "zoo"


def _policy_ids(zoo: Zoo, keys: list[str], scripted_sigma: float) -> list[str]:
    from pplkit.record.policies import behaviour_policy_id

    return ["random" if k == "random" else behaviour_policy_id(zoo.env.env_id, "scripted", scripted_sigma)
            if k == "scripted" else zoo.get(k).id for k in keys]


def build(recipe: Recipe, out: Path | str | None = None, *, only: str | None = None, force: bool = False,
          notify: Notify | None = None, progress: Any = None, executor: Executor | None = None,
          allow_training: bool = False) -> BuildResult:
    """Run (or bring up to date) every stage of ``recipe`` into ``out``.

    ``only`` runs one stage (its inputs must exist); ``force`` re-runs stages even when up to
    date. ``notify`` gets one line per stage event; ``progress`` is handed to the stages'
    progress callbacks (the CLI passes rich progress bars). The output folder is locked for
    the whole build: a second build into it fails at once. ``executor``
    (:mod:`pplkit.executor`) runs the training, the recording and the critic pass as its
    units; this process still writes every file, and they are the same files.
    A recipe whose oracle must be trained is refused, saying what training it would start
    and how long it would take, unless ``allow_training`` (``pplkit build --train``);
    ``progress("oracle")`` then gives the training's :class:`~pplkit.oracle.train.TrainReporter`.
    """
    if only is not None and only not in STAGES:
        raise PplkitError(f"unknown stage {only!r}", f"use one of {', '.join(STAGES)}")
    out = Path(out) if out is not None else _default_folder(recipe)
    check_build_output(recipe, out)
    created = not out.exists()
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise PplkitError(f"cannot create the build folder {out}: {exc.strerror or exc}",
                          "check that its parent folder is writable, or pass another --out") from exc
    try:
        with output_lock(out):
            # A killed earlier build may have left locks and temps (held ones are left alone).
            sweep_stale(out)
            return _build_locked(recipe, out, only=only, force=force, notify=notify, progress=progress,
                                 executor=executor, allow_training=allow_training)
    except BaseException:
        if created:  # refused before any stage wrote: leave no empty folder behind
            with contextlib.suppress(OSError):
                out.rmdir()
        raise


class _StageRunner:
    """Runs a build's stages: each is skipped when up to date, else run and recorded.

    A stage is up to date when ``build.json`` records it done with the same key and its
    outputs still hold what it wrote. Running marks it ``started`` first, so a killed build
    knows which stage's partial work (a journal, a training run) it may resume; a stage that
    raises (refused, failed, Ctrl-C) is marked ``failed`` with the error instead, and resumes
    the same way. Only a SIGKILL leaves ``started``.
    """

    def __init__(self, state: BuildState, only: str | None, force: bool) -> None:
        self.state, self.only, self.force = state, only, force
        self.reports: list[StageReport] = []

    def wanted(self, stage: str) -> bool:
        return self.only is None or self.only == stage

    def run(self, stage: str, key: str, outputs: Callable[[], dict[str, str]], work: Callable[[bool], None]) -> dict[str, str]:
        """Bring ``stage`` up to date; ``work(resumable)`` does the job. Returns the outputs' checksums.

        ``resumable`` is whether the last build started this stage with the same key and did
        not finish it; ``work`` decides whether its partial output can be continued. A missing
        output has the checksum ``""``.
        """
        current = outputs()
        if not self.wanted(stage) or (not self.force and self.state.done(stage, key, current)):
            self.reports.append(StageReport(stage, "skipped" if self.wanted(stage) else "not run", current, 0.0, key))
            return current
        resumable = not self.force and self.state.started(stage) == key
        self.state.mark(stage, key, "started")
        t0 = time.perf_counter()
        try:
            work(resumable)
        except BaseException as exc:
            # A refused or interrupted stage says so (its partial work, a journal, may still resume)
            error = "interrupted" if isinstance(exc, KeyboardInterrupt) else getattr(exc, "message", None) or repr(exc)
            with contextlib.suppress(Exception):
                self.state.mark(stage, key, "failed", seconds=time.perf_counter() - t0, error=str(error))
            raise
        seconds = time.perf_counter() - t0
        current = outputs()
        self.state.mark(stage, key, "done", current, seconds)
        self.reports.append(StageReport(stage, "ran", current, seconds, key))
        return current


def _build_locked(recipe: Recipe, out: Path, *, only: str | None, force: bool, notify: Notify | None,
                  progress: Any, executor: Executor | None, allow_training: bool) -> BuildResult:
    """:func:`build` with ``out`` created and locked."""
    say = notify or (lambda line: None)
    stages = _StageRunner(BuildState(out), only, force)
    files: dict[str, Path] = {}

    def result() -> BuildResult:
        return BuildResult(out=out, stages=stages.reports, files=files)

    # ---- oracle
    zoo_dir = _resolve_zoo(recipe, out)
    if recipe.zoo_path is not None:
        if not (zoo_dir / ZOO_FILE).is_file():
            raise PplkitError(f"the recipe's zoo {zoo_dir} has no {ZOO_FILE}", "train it first, or fix [oracle] zoo")
        zoo_sum = zoo_checksum(zoo_dir) or ""
        stages.reports.append(StageReport("oracle", "given", {"zoo": str(zoo_dir)}, 0.0, zoo_sum))
    else:
        train = recipe.train_config()

        def train_zoo(resumable: bool) -> None:
            from pplkit.oracle.train import describe_training, is_run_folder, train_oracle

            if not allow_training:
                raise PplkitError(f"recipe {recipe.name!r} has no trained oracle: building it would first "
                                  f"{describe_training(train)}",
                                  "pass --train to start that training, or set [oracle] zoo to a trained zoo "
                                  "(datasets/oracles/ ships one per Meta-World task of the paper)")
            resume = resumable and is_run_folder(zoo_dir) and executor is None
            say(f"oracle: {'resuming' if resume else 'training'} {train.env}: {describe_training(train)} → {zoo_dir}")
            if executor is None:
                reporter = progress("oracle") if progress else None
                train_oracle(None if resume else train, zoo_dir, resume=resume, force=not resume, reporter=reporter)
            else:
                unit = Unit(f"{recipe.name}: oracle training {train.env} seed {train.seed}", train_unit, (train,),
                            cpus=train.threads)
                install_run(executor.run([unit])[0], zoo_dir)

        zoo_sum = stages.run("oracle", _key("oracle", train.to_dict(), {}),
                             lambda: {"zoo.json": zoo_checksum(zoo_dir) or ""}, train_zoo)["zoo.json"]
    files["zoo"] = zoo_dir
    if only == "oracle":
        return result()
    zoo_sum = _required(zoo_sum, "policy zoo", zoo_dir, "oracle")
    zoo = load_zoo(zoo_dir)

    # ---- record
    rollouts_path = out / "rollouts.h5"
    rec = recipe.record_config()

    def record(resumable: bool) -> None:
        from pplkit.record.config import resolve_behaviours
        from pplkit.record.journal import journal_dir
        from pplkit.record.recorder import record_rollouts

        journal = journal_dir(rollouts_path)
        resume = resumable and journal.exists()
        if journal.exists() and not resume:
            shutil.rmtree(journal)  # a journal of other options (or --force): start over
        desc, behaviours, warnings = resolve_behaviours(rec, zoo)
        for warning in warnings:
            say(f"warning: {warning}")
        say(f"record: {', '.join(b.record.id for b in behaviours)} → {rollouts_path}{' (resuming)' if resume else ''}")
        record_rollouts(
            desc.with_seed(rec.seed), behaviours, episodes=rec.episodes, steps=rec.steps,
            seed=rec.seed, max_episode_steps=rec.max_episode_steps, num_envs=rec.num_envs,
            out=rollouts_path, resume=resume, compression=rec.compression, sim_state=rec.sim_state,
            progress=progress("record") if progress else None,
            command=f"pplkit build {recipe.path} (record)", executor=executor,
        )

    rollouts_sum = stages.run("record", _key("record", {**rec.to_dict(), "env": recipe.env}, {"zoo.json": zoo_sum}),
                              lambda: {"rollouts.h5": content_checksum(rollouts_path) or ""}, record)["rollouts.h5"]
    files["rollouts"] = rollouts_path
    rollouts_sum = _required(rollouts_sum, "rollouts file", rollouts_path, "record")
    if only == "record":
        return result()

    # ---- refit (optional): the oracle's critics fitted to the rollouts (CPL); labels and exports use that zoo
    label_zoo_dir, label_zoo_sum = zoo_dir, zoo_sum
    if recipe.refit:
        refit_dir = out / REFIT_DIR
        refit_config = recipe.refit_config()

        def refit(resumable: bool) -> None:
            from pplkit.oracle.refit import refit_zoo

            say(f"refit: {zoo.oracle.id}'s critics, {refit_config.steps:,} steps on {rollouts_path.name} "
                f"(online share {refit_config.online_share:g}) → {refit_dir}")
            refit_zoo(zoo_dir, [rollouts_path], refit_dir, refit_config, replace=True,
                      progress=progress("refit") if progress else None, command=f"pplkit build {recipe.path} (refit)")

        refit_sum = stages.run("refit", _key("refit", refit_config.to_dict(), {"zoo.json": zoo_sum, "rollouts.h5": rollouts_sum}),
                               lambda: {"zoo.json": zoo_checksum(refit_dir) or ""}, refit)["zoo.json"]
        files["refit-zoo"] = refit_dir
        label_zoo_dir, label_zoo_sum = refit_dir, _required(refit_sum, "refit zoo", refit_dir, "refit")
    elif only == "refit":
        raise PplkitError(f"recipe {recipe.name!r} has no [refit] section", "add one (steps = 20000) or run another stage")
    if only == "refit":
        return result()

    # ---- label
    labels_path = out / "labels.h5"
    config = recipe.label_config()
    if config.policies:
        ids = _policy_ids(zoo, list(config.policies), rec.sigma)
        config = dataclasses.replace(config, policies=dict(zip(ids, config.policies.values())))
    oracle_key = str(recipe.label.get("oracle", "oracle"))
    needs_oracle = any(name != "reward" for name in config.score_names)

    def label(resumable: bool) -> None:
        from pplkit.label.labeller import label_rollouts
        from pplkit.oracle.load import load_oracle

        oracle = load_oracle(label_zoo_dir, oracle_key) if needs_oracle else None
        for warning in off_target(zoo, [oracle_key]) if needs_oracle else []:  # the labeller, not only the behaviours
            say(f"warning: labels from {warning}")
        say(f"label: {', '.join(config.score_names)} with {oracle.id if oracle else 'no oracle'} → {labels_path}")
        label_rollouts(config, rollouts_path, oracle, labels_path, progress=progress("label") if progress else None,
                       command=f"pplkit build {recipe.path} (label)", executor=executor)

    labels_sum = stages.run("label", _key("label", {**config.to_dict(), "oracle": oracle_key if needs_oracle else None},
                                          {"rollouts.h5": rollouts_sum, "zoo.json": label_zoo_sum if needs_oracle else ""}),
                            lambda: {"labels.h5": content_checksum(labels_path) or ""}, label)["labels.h5"]
    files["labels"] = labels_path
    labels_sum = _required(labels_sum, "labels file", labels_path, "label")
    if only == "label":
        return result()

    # ---- images (optional): rendered from the rollouts' simulator states, after labelling
    images_path: Path | None = None
    images_sum = ""
    if recipe.images:
        images_path = out / "images.h5"
        im = recipe.render_config()
        segments = im.steps == "segments"

        def render_images(resumable: bool) -> None:
            from pplkit.record.journal import journal_dir
            from pplkit.render.rollouts import render_rollouts

            assert images_path is not None
            journal = journal_dir(images_path)
            resume = resumable and journal.exists()
            if journal.exists() and not resume:
                shutil.rmtree(journal)  # a journal of other options (or --force): start over
            settings = im.settings()
            say(f"images: {settings.size}×{settings.size} from {settings.camera}, "
                f"{'the labelled segments' if segments else 'every step'} → {images_path}{' (resuming)' if resume else ''}")
            render_rollouts(rollouts_path, images_path, settings, labels_path=labels_path if segments else None,
                            processes=im.processes,
                            resume=resume,
                            executor=executor if executor is not None and not executor.in_process else None,
                            progress=progress("images") if progress else None,
                            command=f"pplkit build {recipe.path} (images)")

        image_key = {k: v for k, v in recipe.images.items() if k != "processes"}  # processes do not change the file
        images_sum = stages.run("images", _key("images", image_key, {"rollouts.h5": rollouts_sum,
                                                                    "labels.h5": labels_sum if segments else ""}),
                                lambda: {"images.h5": content_checksum(images_path) or ""}, render_images)["images.h5"]
        files["images"] = images_path
        images_sum = _required(images_sum, "images file", images_path, "images")
    if only == "images":
        return result()

    # ---- export
    exp = dict(recipe.export) or {"formats": ["hdf5"]}  # the stage key: the section as written
    export_config = recipe.export_config()
    formats = list(export_config.formats)
    targets = {
        "hdf5": out / "dataset.h5",
        "cpl": out / "dataset.cpl.npz",
        "pt": out / "dataset.pt.npz",
        "minari": out / "minari",
    }

    def export(resumable: bool) -> None:
        from pplkit.export import export_cpl, export_hdf5, export_minari, export_pt

        frames = {} if images_path is None else {"images": images_path}  # hdf5, cpl and minari carry them
        for fmt in formats:
            say(f"export: {fmt} → {targets[fmt]}")
            if fmt == "hdf5":
                export_hdf5(labels_path, targets[fmt], rollouts=rollouts_path,
                            reference_episodes=export_config.reference_episodes, reference_seed=export_config.reference_seed,
                            compression=export_config.compression, command=f"pplkit build {recipe.path} (export)",
                            oracle=label_zoo_dir, oracle_policy=oracle_key, **frames)
            elif fmt == "cpl":
                export_cpl(labels_path, targets[fmt], rollouts=rollouts_path, layout=export_config.cpl_layout,
                           compress=export_config.cpl_compress, **frames)
            elif fmt == "pt":
                if frames:
                    say(f"warning: Preference-Transformer arrays hold no images: {images_path} is not in {targets[fmt]}")
                export_pt(labels_path, targets[fmt], rollouts=rollouts_path)
            elif fmt == "minari":
                export_minari(labels_path, recipe.name, root=targets[fmt], rollouts=rollouts_path, force=True,
                              reference_episodes=export_config.reference_episodes,
                              reference_seed=export_config.reference_seed, oracle=label_zoo_dir, oracle_policy=oracle_key,
                              jpeg=export_config.minari_jpeg, **frames)

    # the reference scores come from the labels' zoo's oracle (the only checkpoint export may open)
    stages.run("export", _key("export", {**exp, "oracle": oracle_key}, {"labels.h5": labels_sum, "rollouts.h5": rollouts_sum,
                                                                      "zoo.json": label_zoo_sum,
                                                                      **({"images.h5": images_sum} if images_sum else {})}),
               lambda: {fmt: _output_checksum(targets[fmt]) for fmt in formats}, export)
    for fmt in formats:
        files[fmt] = targets[fmt]
    return result()


def build_many(recipes: Sequence[Recipe], outs: Sequence[Path | str | None] | None = None, *, only: str | None = None,
               force: bool = False, notify: Notify | None = None, progress: Callable[[str, str], Any] | None = None,
               executor: Executor | None = None, allow_training: bool = False) -> list[BuildResult]:
    """:func:`build` each recipe into its folder (``outs``, default ``builds/<name>``); results in order.

    With an executor whose units run in other processes (Ray) the recipes are built side by
    side, one driver thread each, so their units share the cluster; otherwise one after another.
    The first error stops the build (the other recipes' unfinished units are cancelled) and
    is raised, naming its recipe when there are several; every finished stage stays
    recorded in its ``build.json``, so the same call continues where it stopped.
    ``progress(recipe name, stage)`` gives a stage's progress callback; ``notify`` lines
    start with the recipe's name when there are several.
    """
    outs = list(outs) if outs is not None else [None] * len(recipes)
    if len(outs) != len(recipes):
        raise ValueError("give one output folder per recipe")
    folders = [Path(o) if o is not None else _default_folder(r) for r, o in zip(recipes, outs)]
    seen: dict[Path, str] = {}
    for recipe, folder in zip(recipes, folders):
        if folder.resolve() in seen:
            raise PplkitError(f"recipes {seen[folder.resolve()]!r} and {recipe.name!r} would both build into {folder}",
                              "give the recipes different names, or build them one at a time with --out")
        seen[folder.resolve()] = recipe.name
    several = len(recipes) > 1

    def one(recipe: Recipe, folder: Path) -> BuildResult:
        say = None if notify is None else (lambda line: notify(f"{recipe.name}: {line}" if several else line))
        bars = None if progress is None else (lambda stage: progress(recipe.name, stage))
        try:
            return build(recipe, folder, only=only, force=force, notify=say, progress=bars, executor=executor,
                         allow_training=allow_training)
        except PplkitError as exc:
            if several:
                raise PplkitError(f"recipe {recipe.name}: {exc.what}", exc.hint) from exc
            raise

    if executor is None or executor.in_process or not several:
        return [one(r, f) for r, f in zip(recipes, folders)]

    def driven(recipe: Recipe, folder: Path) -> BuildResult:
        with executor.driving():
            return one(recipe, folder)

    pool = concurrent.futures.ThreadPoolExecutor(max_workers=len(recipes), thread_name_prefix="pplkit-build")
    futures = [pool.submit(driven, r, f) for r, f in zip(recipes, folders)]
    try:
        concurrent.futures.wait(futures, return_when=concurrent.futures.FIRST_EXCEPTION)
    finally:
        if not all(f.done() for f in futures):  # an error, or Ctrl-C: the others stop at their next unit
            executor.stop()
        pool.shutdown(wait=True)
        executor.clear_stop()
    errors = [f.exception() for f in futures if f.exception() is not None]
    first = next((e for e in errors if not isinstance(e, Cancelled)), errors[0] if errors else None)
    if first is not None:
        raise first
    return [f.result() for f in futures]


def train_unit(config: Any) -> dict[str, bytes]:
    """Train ``config`` in a temporary folder (one unit, on a worker); the run folder's files by relative path."""
    import tempfile

    from pplkit.oracle.train import train_oracle

    with tempfile.TemporaryDirectory(prefix="pplkit-train-") as tmp:
        train_oracle(config, tmp)
        root = Path(tmp)
        return {p.relative_to(root).as_posix(): p.read_bytes() for p in sorted(root.rglob("*"))
                if p.is_file() and not p.name.startswith(".")}


def install_run(files: dict[str, bytes], folder: Path) -> None:
    """Write a trained run (from :func:`train_unit`) into ``folder``, each file atomically, ``zoo.json`` last.

    What an earlier run left there goes first, as ``pplkit oracle train --force`` does.
    """
    from pplkit.oracle.train import EVALS_FILE, RUN_FILE

    for name in (ZOO_FILE, RUN_FILE, EVALS_FILE):
        (folder / name).unlink(missing_ok=True)
    for name in ("checkpoints", "resume"):
        if (folder / name).is_dir():
            shutil.rmtree(folder / name)
    for rel in sorted(files, key=lambda r: r == ZOO_FILE):  # a zoo.json only once its checkpoints are in place
        path = folder / rel
        path.parent.mkdir(parents=True, exist_ok=True)
        with atomic_output(path) as tmp:
            tmp.write_bytes(files[rel])


def _required(checksum: str | None, what: str, path: Path, stage: str) -> str:
    """The checksum of a stage's output that later stages need; raise if the output is missing."""
    if not checksum:  # None or "": the output is missing
        raise PplkitError(f"no {what} at {path}", f"run the {stage} stage first (pplkit build RECIPE --only {stage})")
    return checksum


def _output_checksum(path: Path) -> str:
    """Checksum recorded for an export output: content checksum of h5, file sha256 of npz."""
    if path.suffix == ".h5":
        return content_checksum(path) or ""
    if path.is_file():
        return file_sha256(path)
    if path.is_dir():
        digest = hashlib.sha256()
        for item in sorted(p for p in path.rglob("*") if p.is_file()):
            digest.update(str(item.relative_to(path)).encode())
            digest.update(file_sha256(item).encode())
        return digest.hexdigest()
    return ""
