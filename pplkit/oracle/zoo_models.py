"""A zoo's checkpoints as models: the oracle, or any zoo policy or bare checkpoint, loaded on CPU in eval mode.

``load_oracle(source, key)`` accepts a zoo folder, its ``zoo.json``, or a bare checkpoint
zip. From a zoo the entry is chosen by ``key`` (an id or an alias: ``oracle``, ``0.5``), its
path must stay inside the zoo folder and the zip's sha256 must match zoo.json. Nothing is
unpickled: :mod:`pplkit.oracle.checkpoint` rebuilds the SAC network from the zoo's recorded
architecture and env and reads only tensors (``weights_only=True``) and plain JSON. A bare
zip has no zoo: its layer sizes come from its plain ``policy_kwargs`` or its weight shapes,
its spaces from ``env`` when the caller knows it, else from the zip's readable copies.
Checkpoints packed by :mod:`pplkit.oracle.pack` (no optimizer state) load the same way.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

from pplkit.envs import EnvDescription, describe_env
from pplkit.errors import PplkitError
from pplkit.oracle.checkpoint import Architecture, LoadedSAC, architecture_from_config, load_sac  # noqa: F401 (re-exported)
from pplkit.oracle.zoo import ZOO_FILE, Zoo, ZooEntry, load_zoo, refit_summary, zoo_files, zoo_inputs
from pplkit.storage.checksums import file_sha256


@dataclasses.dataclass
class Oracle:
    """A loaded SAC checkpoint.

    Attributes:
        id: zoo id (the file stem for a bare zip).
        sha256: SHA-256 of the zip.
        path: absolute path of the zip.
        model: a :class:`pplkit.oracle.checkpoint.LoadedSAC` (SB3's own ``SACPolicy``, built
            without unpickling) on CPU, eval mode: ``model.policy``, ``model.actor``,
            ``model.critic`` (twin Q: ``model.critic(obs, act)`` → two (B,1) tensors),
            ``model.observation_space`` / ``action_space``, ``model.predict``.
        alpha: entropy coefficient α (exp(log_ent_coef) when learned, else the fixed value).
        env: env description from zoo.json (``None`` for a bare zip).
        entry: the zoo entry (``None`` for a bare zip).
        refit: for the oracle of a zoo made by ``pplkit oracle refit``, the short form of
            zoo.json's ``refit`` record (:func:`pplkit.oracle.zoo.refit_summary`: parent
            sha256s, rollouts checksums, steps, TD errors before/after); else ``None``.
        inputs: every path the oracle was read from (a zoo's folder, zoo.json and the files
            it names, or the bare zip): a command's outputs must stay clear of them
            (:func:`pplkit.storage.paths.refuse_overlap`).
    """

    id: str
    sha256: str
    path: Path
    model: Any
    alpha: float
    env: EnvDescription | None
    entry: ZooEntry | None = None
    refit: dict[str, Any] | None = None
    inputs: tuple[Path, ...] = ()


def refuse_non_checkpoint(source: Path) -> None:
    """Refuse a file that is neither a zoo's zoo.json nor a zip (``ZOO/CARD.md``, a labels file) before calling it a checkpoint."""
    import zipfile

    if source.is_file() and not zipfile.is_zipfile(source):
        raise PplkitError(f"{source} is not a checkpoint (not a zip) nor a zoo (no {ZOO_FILE})",
                          f"pass the zoo folder{f' {source.parent}' if (source.parent / ZOO_FILE).is_file() else ''}, "
                          "its zoo.json, or a checkpoint .zip")


def _open_zoo(source: Path) -> Zoo | None:
    if source.is_dir() or source.name == ZOO_FILE:
        return load_zoo(source)
    return None


def zoo_architecture(zoo: Zoo) -> Architecture | None:
    """The layer sizes recorded in the zoo's training config (``None`` if it records none)."""
    return architecture_from_config(zoo.meta.get("config"), f"{zoo.folder / ZOO_FILE} config")


def load_zoo_model(zoo: Zoo, entry: ZooEntry, verify: bool = True) -> tuple[Path, LoadedSAC]:
    """(checkpoint path, model) of a zoo entry: path kept inside the zoo, sha256 checked (``verify``),
    network rebuilt from the zoo's env and recorded architecture."""
    path = zoo.checkpoint_path(entry, verify=verify)
    model = load_sac(path, env=zoo.env, architecture=zoo_architecture(zoo), expected_sha256=entry.sha256 if verify else None)
    return path, model


def _refit_of(zoo: Zoo, sha256: str) -> dict[str, Any] | None:
    """The summary of zoo.json's ``refit`` record when the checkpoint ``sha256`` is the one it wrote, else ``None``."""
    record = zoo.meta.get("refit")
    if not isinstance(record, dict) or record.get("checkpoint_sha256") != sha256:
        return None

    return refit_summary(record)


def entropy_coefficient(model: Any) -> float:
    """α of an SB3 SAC: exp(log_ent_coef) when learned (``ent_coef='auto'``), else the constant."""
    import torch

    if getattr(model, "log_ent_coef", None) is not None:
        with torch.no_grad():
            return float(model.log_ent_coef.exp().item())
    return float(model.ent_coef_tensor.item())


def load_policy_model(source: str | Path, key: str = "oracle", verify: bool = True) -> tuple[Any, ZooEntry | None]:
    """The SAC model of a zoo entry (or a bare zip) and its entry (``None`` for a zip)."""
    oracle = load_oracle(source, key=key, verify=verify)
    return oracle.model, oracle.entry


def load_oracle(source: str | Path, key: str = "oracle", verify: bool = True, env: EnvDescription | None = None) -> Oracle:
    """Load a checkpoint from a zoo folder / zoo.json (entry ``key``) or a checkpoint zip.

    From a zoo with ``verify`` the zip's sha256 must equal zoo.json's, else PplkitError; the
    spaces come from the zoo's env. For a bare zip ``env`` (if known) gives the spaces.
    """
    source = Path(source)
    if not source.exists():
        raise PplkitError(f"{source} does not exist", "pass a zoo folder, its zoo.json, or a checkpoint .zip")
    zoo = _open_zoo(source)
    if zoo is not None:
        entry = zoo.get(key)
        path, model = load_zoo_model(zoo, entry, verify=verify)
        sha = entry.sha256 if verify else file_sha256(path)
        return Oracle(id=entry.id, sha256=sha, path=path, model=model, alpha=entropy_coefficient(model), env=zoo.env, entry=entry,
                      refit=_refit_of(zoo, sha), inputs=(source, *zoo_files(zoo)))
    refuse_non_checkpoint(source)
    path = source.resolve()
    model = load_sac(path, env=env)
    return Oracle(id=path.stem, sha256=file_sha256(path), path=path, model=model, alpha=entropy_coefficient(model), env=None,
                  entry=None, inputs=(source, path, *zoo_inputs(source)))


def resolve_policies(
    source: str | Path,
    keys: list[str],
    *,
    env: str | None = None,
    max_episode_steps: int | None = None,
) -> list[tuple[str, Any, EnvDescription, ZooEntry | None]]:
    """For ``pplkit oracle eval``: (id, model, env description, entry) per chosen policy.

    ``keys`` empty = every entry of a zoo. A bare zip needs ``env`` (a task or Gymnasium id).
    """
    source = Path(source)
    if not source.exists():
        raise PplkitError(f"{source} does not exist", "pass a zoo folder, its zoo.json, or a checkpoint .zip")
    zoo = _open_zoo(source)
    out: list[tuple[str, Any, EnvDescription, ZooEntry | None]] = []
    if zoo is None:
        refuse_non_checkpoint(source)
        if env is None:
            raise PplkitError(f"{source} is a bare checkpoint: its environment is unknown", "pass --env TASK_OR_GYM_ID")
        desc = describe_env(env, max_episode_steps=max_episode_steps)
        o = load_oracle(source, env=desc)
        return [(o.id, o.model, desc, None)]
    desc = zoo.env if env is None else describe_env(env)
    if max_episode_steps is not None:
        desc = dataclasses.replace(desc, max_episode_steps=max_episode_steps)
    entries = [zoo.get(k) for k in keys] if keys else list(zoo.entries)
    if not entries:
        raise PplkitError(f"zoo {zoo.folder} has no policies yet", "wait for the first milestone or the end of training")
    cache: dict[str, Any] = {}
    for e in entries:
        if e.path not in cache:  # several milestones may share one checkpoint
            cache[e.path] = load_zoo_model(zoo, e)[1]
        out.append((e.id, cache[e.path], desc, e))
    return out
