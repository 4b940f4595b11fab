"""``pplkit export minari``: the episodes as a Minari dataset, the preferences in a sidecar.

Minari (0.5, HDF5 backend) stores one group per episode; its infos need the same keys at
every step and ``N + 1`` entries, the reset's info first. Our per-step policy labels go
there, aligned with Minari's convention that ``infos[k][t + 1]`` is the info returned by
``step(a_t)``:

| info key | shape | meaning |
|---|---|---|
| ``policy`` | (N+1, 1) int32 | behaviour policy row (``policies/*`` of the sidecar) |
| ``policy_id`` | (N+1,) str | its id |
| ``log_prob`` | (N+1, 1) float32 | entry t+1: log-density of a_t (nats); entry 0 (reset): NaN |
| ``dist_mean``, ``dist_log_std`` | (N+1, act_dim) float32 | entry t+1: parameters of a_t's distribution; entry 0: NaN |
| ``success`` | (N+1, 1) bool | entry t+1: ``info["success"]`` after step t; entry 0: false |

Minari has no notion of segments or pairs: they go to the sidecar
``<root>/<dataset_id>/pplkit_preferences.h5``, a pplkit ``labels`` file whose segment
``episode`` is the Minari episode id (episodes are written in order, ids 0 … E−1) and
``start`` the step within it. Meta-World registers its envs with a lambda, which
``EnvSpec.to_json`` cannot store, so the spec given to Minari uses pplkit's string entry
point ``pplkit.envs:make_metaworld_env`` (id ``pplkit/<task>``); ``recover_environment()``
then works wherever pplkit is installed.

The dataset is built under a hidden temporary root beside the target and moved into place
once complete, so a crash never leaves a half dataset under its id.

With frames (``images=``, an ``images`` file of the labels' rollouts, or the rollouts' own
``frames/*``) the observations become Minari's Dict observations: the observation space is
``Dict(state=<the env's Box>, image=Box(0, 255, (H, W, 3), uint8))`` and each episode holds
``observations/state (N+1, obs_dim)`` and ``observations/image (N+1, H, W, 3)``, entry ``t``
the view of s_t and entry ``N`` the episode's final observation (``frames/final_image``).
That needs a frame of every step (``pplkit render`` without a labels file, or ``record
--render``); frames of the labelled segments only are refused. Minari 0.5 stores an image
space (uint8, 0–255, at least 32 × 32) JPEG-encoded and decodes it when loading, so the
pixels Minari returns differ from ``frames/image`` by JPEG's error; the HDF5 export keeps
them exact, and so does ``jpeg=False`` (``--no-jpeg``, Minari 0.5.4's ``jpeg_encoding=False``:
raw uint8 arrays, about 4× larger). Episodes go to Minari one at a time (memory: one
episode's frames).
"""

from __future__ import annotations

import contextlib
import dataclasses
import os
import re
import shutil
import warnings
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np

from pplkit.envs import METAWORLD_ENTRY_POINT, EnvDescription
from pplkit.errors import PplkitError
from pplkit.export.config import ExportConfig
from pplkit.export.frames import export_frames, frames_origin
from pplkit.export.reference import source_reference_scores
from pplkit.export.source import ExportResult, load_source
from pplkit.oracle.zoo import zoo_inputs
from pplkit.storage.atomic import output_lock
from pplkit.storage.images import Frames
from pplkit.storage.labels import write_labels
from pplkit.storage.paths import refuse_overlap
from pplkit.storage.rollouts import Rollouts

SIDECAR = "pplkit_preferences.h5"
# Minari's own id grammar, stricter: (namespace/)*name-vN from word characters and dashes.
DATASET_ID_RE = re.compile(r"^(?:[A-Za-z0-9_][A-Za-z0-9_-]*/)*[A-Za-z0-9_][A-Za-z0-9_-]*-v\d+$")


def import_minari() -> Any:
    """``import minari``, or a :class:`PplkitError` saying how to install it."""
    try:
        import minari
    except ImportError as exc:
        raise PplkitError("minari is not installed (needed by pplkit export minari)",
                          "install pplkit[minari], e.g. pip install 'pplkit[minari]'") from exc
    return minari


def check_dataset_id(dataset_id: str) -> str:
    """Refuse ids that could escape the datasets root or that Minari cannot parse."""
    if ".." in dataset_id or dataset_id.startswith(("/", "~")) or "\\" in dataset_id or os.path.isabs(dataset_id):
        raise PplkitError(f"unsafe Minari dataset id {dataset_id!r}",
                          "use a relative id without '..', such as pplkit/pendulum/mixed-v0")
    if not DATASET_ID_RE.match(dataset_id):
        raise PplkitError(f"malformed Minari dataset id {dataset_id!r}",
                          "use (namespace/)name-vN with letters, digits, '_' and '-', such as pplkit/pendulum/mixed-v0")
    try:  # Minari's own parser is stricter (a namespace of one letter is refused): ask it before any work
        from minari.dataset.minari_dataset import parse_dataset_id
    except ImportError:
        return dataset_id
    try:
        parse_dataset_id(dataset_id)
    except ValueError as exc:
        raise PplkitError(f"malformed Minari dataset id {dataset_id!r} ({' '.join(str(exc).split())})",
                          "use (namespace/)name-vN such as pplkit/pendulum/mixed-v0") from exc
    return dataset_id


def datasets_root(root: Path | str | None) -> Path:
    """The Minari datasets root: ``root``, else ``$MINARI_DATASETS_PATH``, else ``~/.minari/datasets``."""
    if root is None:
        root = os.environ.get("MINARI_DATASETS_PATH") or Path.home() / ".minari" / "datasets"
    path = Path(root)
    if ".." in path.parts:
        raise PplkitError(f"unsafe Minari root {str(root)!r}", "give the folder without '..' components")
    return path.absolute()


def env_spec(desc: EnvDescription) -> Any:
    """A Gymnasium ``EnvSpec`` with a string entry point that ``EnvSpec.to_json`` can store."""
    import gymnasium as gym
    from gymnasium.envs.registration import EnvSpec

    if desc.source == "metaworld":
        spec_id = f"pplkit/{desc.env_id}"
        kwargs = {"task": desc.env_id, "seed": desc.seed, "max_episode_steps": desc.max_episode_steps, **desc.kwargs}
        spec = EnvSpec(id=spec_id, entry_point=METAWORLD_ENTRY_POINT, kwargs=kwargs, disable_env_checker=True)
        if spec_id not in gym.envs.registry:  # so gym.make("pplkit/<task>") works in this process too
            gym.register(id=spec_id, entry_point=METAWORLD_ENTRY_POINT, kwargs=kwargs, disable_env_checker=True)
        return spec
    base = gym.spec(desc.env_id)
    return dataclasses.replace(
        base,
        kwargs={**base.kwargs, **desc.kwargs},
        max_episode_steps=desc.max_episode_steps or base.max_episode_steps,
        disable_env_checker=True,
    )


def image_observation_space(r: Rollouts, frames: Frames) -> Any:
    """``Dict(state=<observation space>, image=Box(0, 255, (H, W, 3), uint8))``."""
    import gymnasium as gym

    H, W = frames.size
    return gym.spaces.Dict({"state": r.observation_space,
                            "image": gym.spaces.Box(0, 255, (H, W, 3), dtype=np.uint8)})


def check_frames_cover_every_step(frames: Frames, r: Rollouts, origin: str) -> None:
    """Minari's observations are every step's: refuse frames of only some steps, or without final views."""
    if frames.n_frames != r.n_steps or frames.final_image is None:
        what = (f"frames of {frames.n_frames} of the {r.n_steps} steps" if frames.n_frames != r.n_steps
                else "no frames/final_image (the view of each episode's final observation)")
        raise PplkitError(f"{origin} has {what}; Minari's image observations need every step's frame and each "
                          "episode's final one",
                          "render every step (pplkit render ROLLOUTS --out IMAGES, without a labels file)")


def iter_episode_buffers(r: Rollouts, frames: Frames | None = None) -> Any:
    """Minari ``EpisodeBuffer`` s, one episode at a time; with ``frames`` (a frame of every step)
    Dict observations ``{"state", "image"}`` of N + 1 entries (the last ``frames/final_image``)."""
    from minari.data_collector import EpisodeBuffer

    ids = np.array(r.policy_ids(), dtype=str)
    act_dim = r.actions.shape[1]
    for e in range(r.n_episodes):
        sl = r.episode_slice(e)
        n = sl.stop - sl.start
        pol = int(r.episode_policy[e])
        nan_row = np.full((1, act_dim), np.nan, dtype=np.float32)
        infos = {
            "policy": np.full((n + 1, 1), pol, dtype=np.int32),
            "policy_id": [str(ids[pol])] * (n + 1),  # a list: h5py cannot write numpy unicode arrays
            "log_prob": np.concatenate([[np.nan], r.log_prob[sl]]).astype(np.float32)[:, None],
            "dist_mean": np.concatenate([nan_row, r.dist_mean[sl]]).astype(np.float32),
            "dist_log_std": np.concatenate([nan_row, r.dist_log_std[sl]]).astype(np.float32),
            "success": np.concatenate([[False], r.success[sl]]).astype(bool)[:, None],
        }
        seed = int(r.episode_seed[e])
        observations: Any = np.concatenate([r.observations[sl], r.final_observation[e][None]]).astype(np.float32)
        if frames is not None:  # frames cover every step, in step order: frame row = step row
            image = np.concatenate([np.asarray(frames.image[sl.start:sl.stop]), np.asarray(frames.final_image[e])[None]])
            observations = {"state": observations, "image": image.astype(np.uint8, copy=False)}
        yield EpisodeBuffer(
            id=e,
            seed=seed if seed >= 0 else None,
            observations=observations,
            actions=np.asarray(r.actions[sl], dtype=np.float32),
            rewards=np.asarray(r.rewards[sl], dtype=np.float64),
            terminations=np.asarray(r.terminations[sl], dtype=bool),
            truncations=np.asarray(r.truncations[sl], dtype=bool),
            infos=infos,
        )


@contextlib.contextmanager
def _minari_root(path: Path) -> Iterator[None]:
    """Point Minari (which reads ``$MINARI_DATASETS_PATH`` on every call) at ``path`` for a while."""
    old = os.environ.get("MINARI_DATASETS_PATH")
    os.environ["MINARI_DATASETS_PATH"] = str(path)
    try:
        yield
    finally:
        if old is None:
            os.environ.pop("MINARI_DATASETS_PATH", None)
        else:
            os.environ["MINARI_DATASETS_PATH"] = old


def _move_into_place(tmp_root: Path, root: Path, dataset_id: str, force: bool) -> Path:
    """Move the finished dataset folder (and new namespace metadata) from ``tmp_root`` to ``root``."""
    final = root / dataset_id
    parts = dataset_id.split("/")
    for depth in range(1, len(parts)):  # namespace levels: keep existing metadata, add missing
        ns = "/".join(parts[:depth])
        meta = tmp_root / ns / "namespace_metadata.json"
        (root / ns).mkdir(parents=True, exist_ok=True)
        if meta.is_file() and not (root / ns / meta.name).exists():
            shutil.copy2(meta, root / ns / meta.name)
    trash = None
    if final.exists():
        if not force:
            raise PplkitError(
                f"Minari dataset {dataset_id} already exists in {root}",
                "pass --force to replace it, or bump its version (-v1)",
            )
        trash = final.parent / f".{final.name}.old-{os.getpid()}"
        os.replace(final, trash)
    os.replace(tmp_root / dataset_id, final)
    if trash is not None:
        shutil.rmtree(trash, ignore_errors=True)
    return final


def export_minari(
    config: ExportConfig,
    labels: Path | str,
    dataset_id: str,
    *,
    root: Path | str | None = None,
    rollouts: Path | str | None = None,
    force: bool = False,
    oracle: Path | str | None = None,
    oracle_policy: str = "oracle",
    images: Path | str | None = None,
    notify: Callable[[str], None] | None = None,
) -> ExportResult:
    """Write Minari dataset ``dataset_id`` under ``root`` and its preference sidecar.

    ``config``: the export's options; this format reads ``reference_episodes``,
    ``reference_seed`` and ``minari_jpeg``.

    ``oracle`` (a zoo folder or checkpoint zip) is what oracle reference episodes use, as
    for :func:`pplkit.export.hdf5.export_hdf5`. ``images``: an images file of the labels'
    rollouts with a frame of every step (default: the rollouts' own frames, if any): the
    observations become ``Dict(state, image)`` (see the module docstring). ``minari_jpeg=False``
    stores the frames raw (Minari 0.5.4's ``jpeg_encoding=False``): exact, and larger. ``notify``
    gets a line before reference episodes are recorded."""
    jpeg, reference_episodes, reference_seed = config.minari_jpeg, config.reference_episodes, config.reference_seed
    check_dataset_id(dataset_id)
    root_path = datasets_root(root)
    outputs = {"the Minari dataset": root_path / dataset_id, "its temporary folder": root_path / f".pplkit-minari-tmp-{os.getpid()}"}
    inputs = {"the labels file it reads": labels, "the rollouts file it reads": rollouts,
              "the images file it reads": images, "the oracle it reads": zoo_inputs(oracle)}
    refuse_overlap(outputs, inputs, into={"--out": root_path})
    minari = import_minari()
    src = load_source(labels, rollouts)
    refuse_overlap(outputs, {"the rollouts file the labels were made from": src.rollouts_path})
    r, lb = src.rollouts, src.labels
    frames, _ = export_frames(src, images)
    observation_space = r.observation_space
    encoding: dict[str, Any] = {}
    if frames is not None:
        check_frames_cover_every_step(frames, r, frames_origin(src, images))
        observation_space = image_observation_space(r, frames)
        if not jpeg:
            import inspect

            if "jpeg_encoding" not in inspect.signature(minari.create_dataset_from_buffers).parameters:
                raise PplkitError(f"minari {minari.__version__} always stores images JPEG-encoded",
                                  "install minari 0.5.4 or later for --no-jpeg, or keep JPEG")
            encoding["jpeg_encoding"] = False
    ref = source_reference_scores(
        src, episodes=reference_episodes, seed=reference_seed, oracle=oracle, oracle_policy=oracle_policy, notify=notify
    )
    final = root_path / dataset_id
    if final.exists() and not force:
        raise PplkitError(
            f"Minari dataset {dataset_id} already exists in {root_path}",
            "pass --force to replace it, or bump its version (-v1)",
        )
    try:
        final.parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise PplkitError(f"cannot create folder {final.parent} for Minari dataset {dataset_id}: {exc.strerror or exc}",
                          "check that the --root folder is writable and the disk is not full") from exc
    tmp_root = root_path / f".pplkit-minari-tmp-{os.getpid()}"
    with output_lock(final):
        shutil.rmtree(tmp_root, ignore_errors=True)
        try:
            tmp_root.mkdir(parents=True)
            score_kwargs: dict[str, Any] = {}
            if ref.get("ref_max_score") is not None:  # both or none: Minari would run 100 random episodes
                score_kwargs = {"ref_min_score": ref["ref_min_score"], "ref_max_score": ref["ref_max_score"],
                                # Minari: the episodes both references average (pplkit makes them one count)
                                "num_episodes_average_score": int(ref["num_episodes"])}
            with _minari_root(tmp_root), warnings.catch_warnings():
                warnings.simplefilter("ignore")  # Minari warns about every unset optional metadata field
                minari.create_dataset_from_buffers(
                    dataset_id,
                    buffer=iter_episode_buffers(r, frames),  # one episode in memory at a time
                    env=env_spec(r.env),
                    observation_space=observation_space,
                    action_space=r.action_space,
                    algorithm_name="pplkit record",
                    description=(f"pplkit export of {src.labels_path.name}: {r.n_episodes} episodes of "
                                 f"{len(r.policies)} behaviour policies; preference pairs in {SIDECAR}"),
                    data_format="hdf5",
                    **score_kwargs,
                    **encoding,
                )
            side = dataclasses.replace(lb, provenance={
                **lb.provenance,
                "minari": {"dataset_id": dataset_id, "episode_ids": "segments/episode is the Minari episode id"},
                "reference_scores": ref,
            })
            write_labels(tmp_root / dataset_id / SIDECAR, side)
            final = _move_into_place(tmp_root, root_path, dataset_id, force)
        except OSError as exc:  # disk full, permissions: Minari's own writes raise plain OSErrors
            raise PplkitError(f"could not write Minari dataset {dataset_id} in {root_path}: {exc.strerror or exc}",
                              "check free disk space and permissions of the --out folder") from exc
        finally:
            shutil.rmtree(tmp_root, ignore_errors=True)
    return ExportResult(final, "minari", lb.n_pairs, lb.n_segments,
                        {"dataset_id": dataset_id, "root": str(root_path), "episodes": r.n_episodes, "sidecar": str(final / SIDECAR),
                         "images": None if frames is None else list(frames.size), "reference_scores": ref})
