"""Refit an oracle's critic on recorded rollouts, CPL's way: ``pplkit oracle refit ZOO ROLLOUTS.h5… --steps N --out ZOO2``.

Why: the labels come from the oracle's critic, and a critic trained on its own policy's
replay data is only fitted where that policy goes. CPL retrained its oracle's critic with the
rollouts added to the replay buffer (its SAC with a dataset path and ``freeze_actor_steps``),
which lowers the TD error on exactly the states that are labelled; PPL did not.

:func:`refit_zoo` loads the zoo's oracle (no unpickling: :mod:`pplkit.oracle.checkpoint`),
puts every step of the rollouts files into one pool (:func:`pplkit.oracle.transitions.rollouts_transitions`:
[−1, 1] actions, ``done`` = termination only, s' of an episode's last step its final observation)
and trains **the critics only** for ``steps`` gradient steps with SB3's own critic update
(:func:`pplkit.oracle.critic_fit.fit_critic`): Adam at the zoo's learning rate, the
checkpoint's γ and Polyak τ, **actor and α frozen**, so π* and every KL term of the labels are
as they were, bit for bit.

**Online data.** A packed zoo keeps no replay buffer, so the oracle's own data is made
fresh: before the refit, ``online_steps`` steps (default ``steps``: the one env step per
gradient step SAC would have collected meanwhile) of episodes of the frozen actor's sampled
policy are collected on ``num_envs`` envs in lockstep (envs seeded ``seed + 40000 + i``), and
``online_share`` of every minibatch (default 0.5, RLPD's symmetric sampling as in training
with demos) is drawn from them, the rest from the rollouts. With the actor frozen, its
episodes collected up front or during the refit come from the same distribution.

**What is measured.** The TD error, the mean squared Bellman error under the model's own
target (per twin critic, then their mean), before and after, on the rollouts and on
``heldout_episodes`` further oracle episodes that the refit never sees (envs seeded
``seed + 50000 + i``, disjoint from the online ones).

**The output** ``out`` is a new zoo folder: the parent's behaviour checkpoints copied byte for
byte (the zoo is self-contained: zoo.json paths stay inside it), the oracle entry — same id,
same actor — pointing at ``<checkpoint>-refit.zip`` (written as :mod:`pplkit.oracle.pack`
writes: the parent zip's members with the new ``policy.pth`` and fresh, empty optimizer
states; checked to load with :func:`pplkit.oracle.checkpoint.load_sac`), and zoo.json's
``refit`` record (:func:`refit_record`'s keys: parent zoo.json and oracle sha256s, rollouts
``content_sha256``, settings, TD errors). It is written into a temporary folder beside
``out`` and renamed into place, so the whole folder appears or nothing does.
"""

from __future__ import annotations

import contextlib
import dataclasses
import datetime as _dt
import io
import json
import math
import os
import platform
import shutil
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from pplkit._version import __version__
from pplkit.errors import PplkitError
from pplkit.options import CheckedConfig, option
from pplkit.oracle.zoo import ZOO_FILE, Zoo, ZooEntry, load_zoo, refit_summary, write_zoo, zoo_inputs
from pplkit.storage.atomic import output_lock, pid_alive
from pplkit.storage.checksums import file_sha256
from pplkit.storage.paths import refuse_overlap
from pplkit.threads import compute_threads

MAX_REFIT_STEPS = 1_000_000  # SAC's whole training on a Meta-World task; at ≈ 200 steps/s already 1.4 h
MAX_ONLINE_STEPS = 1_000_000
ONLINE_SEED_OFFSET = 40_000  # online episodes: envs seeded seed + 40_000 + i, noise generator likewise
HELDOUT_SEED_OFFSET = 50_000  # held-out episodes: seed + 50_000 + i (disjoint from the online ones)
TD_SEED_OFFSET = 60_000  # the a' draws of the TD error
REFIT_FORMAT = 1
REFIT_SUFFIX = "-refit"
TEMP_PREFIX = ".refit-tmp-"
SB3_DEFAULTS = {"lr": 3e-4, "batch_size": 256, "gamma": 0.99, "tau": 0.005, "target_update_interval": 1}
TD_DEFINITION = ("mean over transitions of (Q_i(s,a) - y)^2 per twin critic i, then the mean over the twins; "
                 "y = r + gamma (1 - done) (min_i Qtarget_i(s',a') - alpha log pi(a'|s')), a' ~ pi(.|s') of the "
                 "same model (its own target critics), done = termination only")


@dataclasses.dataclass(frozen=True)
class RefitConfig(CheckedConfig):
    """Every option of ``pplkit oracle refit`` (and of a recipe's ``[refit]``) but its inputs and output, checked when built.

    Attributes:
        steps: gradient steps of the critic refit (1 … 1,000,000).
        batch_size: rows per minibatch; ``None`` = the zoo's training batch (zoo.json
            ``config.batch_size``), else the checkpoint's, else SB3's 256.
        online_share: fraction of each minibatch drawn from fresh oracle episodes, in [0, 1);
            0 refits on the rollouts alone.
        online_steps: oracle env steps collected up front for that share, in whole episodes;
            ``None`` = ``steps`` (SAC collects one env step per gradient step).
        heldout_episodes: oracle episodes never trained on, for the held-out TD error.
        seed: seed of the minibatches, of a' in the update, of the online and held-out
            episodes (envs ``seed + 40000 + i`` and ``seed + 50000 + i``) and of the TD draws.
        num_envs: envs stepped together while collecting oracle episodes.
        threads: torch CPU threads (1: robust on a busy machine, as for training).
    """

    steps: int = option(help="Gradient steps of the critic refit (at most 1,000,000). Required.", low=1,
                        high=MAX_REFIT_STEPS, hint="pass e.g. 20000 gradient steps (at most 1,000,000)")
    batch_size: int | None = option(None, positive=True, high=65_536,
                                    help="Rows per minibatch (default: the zoo's training batch, else 256).")
    online_share: float = option(0.5, low=0, high=1, high_open=True,
                                 help="Fraction of each minibatch from fresh oracle episodes [0.5; 0 = rollouts only].",
                                 hint="0.5 draws half of each batch from the oracle's own episodes")
    online_steps: int | None = option(
        None, positive=True, high=MAX_ONLINE_STEPS,
        help="Oracle env steps collected up front for that share, in whole episodes (default: --steps).")
    heldout_episodes: int = option(5, positive=True, high=1000,
                                   help="Held-out oracle episodes for the TD error the refit never trains on [5].")
    seed: int = option(0, seed=True, help="Seed of the minibatches, the oracle episodes and the TD draws [0].")
    num_envs: int = option(8, positive=True, high=64, help="Envs stepped together while collecting oracle episodes [8].")
    threads: int = option(1, positive=True, help="Torch CPU threads [1].")

    def check_rules(self) -> None:
        """Raise :class:`PplkitError` for options that do not go together (the ranges are checked before)."""
        if self.online_share == 0 and self.online_steps is not None:
            raise PplkitError("online-steps needs an online share above 0", "drop --online-steps or pass --online-share 0.5")

    def effective_online_steps(self) -> int:
        """Oracle steps collected for the online share (0 without one)."""
        if self.online_share == 0:
            return 0
        return self.online_steps if self.online_steps is not None else self.steps

    def to_dict(self) -> dict[str, Any]:
        """Every option as plain JSON (zoo.json's record, the build's stage key)."""
        return dataclasses.asdict(self)


@dataclasses.dataclass
class RefitResult:
    """What :func:`refit_zoo` wrote: the new zoo (loaded back from ``out``) and its ``refit`` record."""

    zoo: Zoo
    record: dict[str, Any]


Notify = Callable[[str], None]
ProgressFn = Callable[[int, int], None]


# --------------------------------------------------------------------------- checks before any work


def is_refit_zoo(folder: Path) -> bool:
    """Whether ``folder`` holds a zoo written by :func:`refit_zoo` (a zoo.json with a ``refit`` record)."""
    try:
        data = json.loads((Path(folder) / ZOO_FILE).read_text())
    except (OSError, ValueError):
        return False
    return isinstance(data, dict) and isinstance(data.get("refit"), dict)


def check_refit_output(out: Path, zoo: Path, rollouts: Sequence[Path], replace: bool = False) -> Path:
    """Refuse an ``out`` that is or lies inside the zoo or an input, or holds anything (unless ``replace`` and it
    holds an earlier refit zoo); its parent must exist. Returns ``out``."""
    out = Path(out)
    refuse_overlap({"--out": out}, {"the zoo it refits": zoo_inputs(zoo), "the rollouts file": list(rollouts)})
    if out.exists():
        if not out.is_dir():
            raise PplkitError(f"--out {out} is a file", "pass a new folder for the refit zoo")
        if any(out.iterdir()) and not (replace and is_refit_zoo(out)):
            what = "an earlier refit zoo" if is_refit_zoo(out) else "files"
            raise PplkitError(f"--out {out} already holds {what}",
                              "choose a new folder" + (" or pass --force to replace it" if what != "files" else ""))
    if not out.parent.is_dir():
        raise PplkitError(f"folder {out.parent} does not exist", "create it first")
    return out


# --------------------------------------------------------------------------- SAC settings of the zoo


def sac_settings(zoo: Zoo, data: dict[str, Any]) -> dict[str, Any]:
    """The oracle's SAC settings: lr and batch from zoo.json's config, else the checkpoint's plain ``data``; γ, τ and
    the target interval from ``data``; else SB3's defaults. Also the Adam arguments (fused where it trained fused)."""
    config_value = zoo.meta.get("config")
    config: dict[str, Any] = config_value if isinstance(config_value, dict) else {}

    def number(value: Any, kind: type) -> Any:
        ok = isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value) and value > 0
        return kind(value) if ok and (kind is float or float(value).is_integer()) else None

    lr = number(config.get("lr"), float) or number(data.get("learning_rate"), float) or SB3_DEFAULTS["lr"]
    batch = number(config.get("batch_size"), int) or number(data.get("batch_size"), int) or SB3_DEFAULTS["batch_size"]
    gamma = number(data.get("gamma"), float) or SB3_DEFAULTS["gamma"]
    tau = number(data.get("tau"), float) or SB3_DEFAULTS["tau"]
    interval = number(data.get("target_update_interval"), int) or SB3_DEFAULTS["target_update_interval"]
    if not (gamma <= 1.0 and tau <= 1.0):
        raise PplkitError(f"the oracle's checkpoint records gamma {gamma} and tau {tau}", "both must lie in (0, 1]")
    fused = config.get("fused_adam") is True
    return {"lr": lr, "batch_size": batch, "gamma": gamma, "tau": tau, "target_update_interval": interval,
            "optimizer_kwargs": {"fused": True} if fused else {}}


# --------------------------------------------------------------------------- the checkpoint


def write_refit_checkpoint(src: Path, dst: Path, model: Any, parent: Any) -> str:
    """Write ``dst``: the SB3 zip ``src`` with ``model``'s weights as ``policy.pth`` and empty optimizer states.

    The format :mod:`pplkit.oracle.pack` writes (every other member byte for byte). Checked
    after writing: it loads with pplkit's loader (``parent``'s env and architecture), its actor
    and α are ``parent``'s and its critics ``model``'s. Returns its sha256.
    """
    import torch

    from pplkit.oracle.checkpoint import load_sac
    from pplkit.oracle.pack import packed_members, write_members

    members = packed_members(src)
    buf = io.BytesIO()
    torch.save(model.policy.state_dict(), buf)
    members["policy.pth"] = buf.getvalue()
    write_members(dst, members)
    env, architecture = parent["env"], parent["architecture"]
    back = load_sac(dst, env=env, architecture=architecture)
    want = model.policy.state_dict()
    got = back.policy.state_dict()
    old = parent["model"].policy.state_dict()
    same = (want.keys() == got.keys() and all(torch.equal(want[k], got[k]) for k in want)
            and all(torch.equal(old[k], got[k]) for k in got if k.startswith("actor.")))
    same_alpha = ((back.log_ent_coef is None) == (parent["model"].log_ent_coef is None)
                  and (back.log_ent_coef is None or torch.equal(back.log_ent_coef, parent["model"].log_ent_coef)))
    if not (same and same_alpha):
        dst.unlink(missing_ok=True)
        raise PplkitError(f"the refit checkpoint {dst} does not hold the refit critics with the oracle's actor",
                          "report this bug; the parent zoo is untouched")
    return file_sha256(dst)


def _refit_path(entry: ZooEntry, taken: set[str]) -> str:
    """``dir/stem-refit.zip`` beside the oracle's checkpoint, not a path another entry uses."""
    rel = Path(entry.path)
    k = 0
    while True:
        name = f"{rel.stem}{REFIT_SUFFIX}{'' if k == 0 else f'-{k}'}{rel.suffix or '.zip'}"
        candidate = (rel.parent / name).as_posix()
        if candidate not in taken:
            return candidate
        k += 1


# --------------------------------------------------------------------------- the folder, atomically


def _sweep_temps(out: Path) -> None:
    """Remove temporary folders beside ``out`` that killed refits (dead processes) left."""
    prefix = f".{out.name}{TEMP_PREFIX}"
    for entry in out.parent.iterdir():
        pid = entry.name[len(prefix):]
        if entry.name.startswith(prefix) and pid.isdigit() and not pid_alive(int(pid)) and entry.is_dir():
            shutil.rmtree(entry, ignore_errors=True)


@contextlib.contextmanager
def _folder_via_temp(out: Path) -> Any:
    """Yield a fresh temporary folder beside ``out``; on success rename it to ``out`` (replacing what is there), else
    remove it. The caller holds ``out``'s lock and has checked that ``out`` may be replaced."""
    tmp = out.parent / f".{out.name}{TEMP_PREFIX}{os.getpid()}"
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir()
    trash = out.parent / f".{out.name}{TEMP_PREFIX}old-{os.getpid()}"
    try:
        yield tmp
        moved = False
        if out.exists() and any(out.iterdir()):
            os.replace(out, trash)
            moved = True
        elif out.exists():
            out.rmdir()
        try:
            os.replace(tmp, out)
        except OSError:
            if moved:
                os.replace(trash, out)  # the earlier zoo goes back where it was
            raise
    except OSError as exc:
        raise PplkitError(f"could not write {out}: {exc.strerror or exc}",
                          "check free disk space and permissions of the folder") from exc
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
        shutil.rmtree(trash, ignore_errors=True)


# --------------------------------------------------------------------------- the refit


def _utc_now() -> str:
    return _dt.datetime.now(_dt.timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ")


def _versions() -> dict[str, str]:
    import stable_baselines3
    import torch

    return {"pplkit": __version__, "stable_baselines3": stable_baselines3.__version__, "torch": torch.__version__,
            "numpy": np.__version__, "python": platform.python_version()}


def refit_zoo(
    zoo: Path | str,
    rollouts: Sequence[Path | str],
    out: Path | str,
    config: RefitConfig,
    *,
    replace: bool = False,
    progress: ProgressFn | None = None,
    notify: Notify | None = None,
    command: str | None = None,
) -> RefitResult:
    """Refit the critics of ``zoo``'s oracle on ``rollouts`` and write the new zoo ``out`` (module doc).

    ``replace`` lets ``out`` be an earlier refit zoo, replaced whole (``--force``; the build's
    own folder); any other non-empty ``out`` is refused. ``progress(done, total)`` follows the
    gradient steps; ``notify`` gets one line per phase. Every check runs before any work, and
    nothing appears at ``out`` unless all of it succeeded.
    """
    say = notify or (lambda line: None)
    zoo_dir = Path(zoo)
    paths = [Path(p) for p in rollouts]
    if not paths:
        raise PplkitError("no rollouts file given", "pass one or more ROLLOUTS.h5 files of the zoo's task")
    if len({p.resolve() for p in paths}) != len(paths):
        raise PplkitError("a rollouts file is given twice", "pass each file once")
    for p in paths:
        if not p.is_file():
            raise PplkitError(f"rollouts file {p} does not exist" if not p.exists() else f"rollouts {p} is not a file",
                              "pass ROLLOUTS.h5 files written by pplkit record")
    if not zoo_dir.exists():
        raise PplkitError(f"zoo folder {zoo_dir} does not exist", "pass the --out folder of pplkit oracle train")
    parent = load_zoo(zoo_dir)
    out = check_refit_output(Path(out), parent.folder, paths, replace)
    with output_lock(out):
        _sweep_temps(out)
        with compute_threads(config.threads):
            record, model, entry, parent_model = _refit(parent, paths, config, say, progress)
        record["command"] = command
        return _write_zoo(parent, out, record, model, entry, parent_model, say)


def _refit(parent: Zoo, paths: list[Path], config: RefitConfig, say: Notify, progress: ProgressFn | None,
           ) -> tuple[dict[str, Any], Any, ZooEntry, dict[str, Any]]:
    """Load, read, collect, measure, fit, measure: the refit record (without the output's fields) and the models."""
    import copy

    from pplkit.oracle.checkpoint import read_checkpoint
    from pplkit.oracle.critic_fit import CriticFit, fit_critic, td_error
    from pplkit.oracle.transitions import Transitions, collect_oracle_transitions, rollouts_transitions
    from pplkit.oracle.zoo_models import load_zoo_model, zoo_architecture

    t_start = time.perf_counter()
    entry = parent.oracle
    for e in parent.entries:  # every checkpoint the new zoo copies is checked now, before any work
        parent.checkpoint_path(e)
    path, model = load_zoo_model(parent, entry)
    data = read_checkpoint(path, entry.sha256).data
    sac = sac_settings(parent, data)
    batch = config.batch_size or sac["batch_size"]
    parts, sources = [], []
    for p in paths:
        t, rec = rollouts_transitions(p, parent.env, model.observation_space, model.action_space)
        parts.append(t)
        sources.append(rec)
    data_r = Transitions.concat(parts)
    say(f"rollouts: {len(data_r):,} transitions from {data_r.episodes} episodes in {len(paths)} file(s)")

    t0 = time.perf_counter()
    online = online_record = None
    n_online = config.effective_online_steps()
    if n_online:
        say(f"collecting ≥ {n_online:,} steps of oracle episodes for the online share ({config.online_share:g})")
        online, online_record = collect_oracle_transitions(
            model, parent.env, env_seed=config.seed + ONLINE_SEED_OFFSET, noise_seed=config.seed + ONLINE_SEED_OFFSET,
            min_steps=n_online, num_envs=config.num_envs)
    say(f"collecting {config.heldout_episodes} held-out oracle episodes")
    heldout, heldout_record = collect_oracle_transitions(
        model, parent.env, env_seed=config.seed + HELDOUT_SEED_OFFSET, noise_seed=config.seed + HELDOUT_SEED_OFFSET,
        episodes=config.heldout_episodes, num_envs=config.num_envs)
    collect_s = time.perf_counter() - t0

    t0 = time.perf_counter()
    td_seed = config.seed + TD_SEED_OFFSET
    sets = {"rollouts": data_r, "heldout_oracle": heldout, **({"online_oracle": online} if online is not None else {})}
    before = {name: td_error(model, t, sac["gamma"], td_seed) for name, t in sets.items()}
    td_s = time.perf_counter() - t0

    parent_model = {"model": copy.deepcopy(model), "env": parent.env, "architecture": zoo_architecture(parent)}
    fit = CriticFit(steps=config.steps, batch_size=batch, online_share=config.online_share if online is not None else 0.0,
                    lr=sac["lr"], gamma=sac["gamma"], tau=sac["tau"], target_update_interval=sac["target_update_interval"],
                    seed=config.seed, optimizer_kwargs=sac["optimizer_kwargs"])
    say(f"refitting the critics: {config.steps:,} steps of {batch} rows ({fit.online_rows()} online), lr {sac['lr']:g}, "
        f"gamma {sac['gamma']:g}, tau {sac['tau']:g}; actor and alpha frozen")
    t0 = time.perf_counter()
    losses = fit_critic(model, data_r, online, fit, progress=progress)
    fit_s = time.perf_counter() - t0
    model.policy.set_training_mode(False)

    t0 = time.perf_counter()
    after = {name: td_error(model, t, sac["gamma"], td_seed) for name, t in sets.items()}
    td_s += time.perf_counter() - t0
    from pplkit.oracle.zoo_models import entropy_coefficient

    tail = losses[-min(len(losses), 100):]
    record = {
        "format": REFIT_FORMAT,
        "what": "CPL's critic refit: the oracle's twin critics and target critics trained on the rollouts' transitions "
                "(and fresh oracle episodes) with SB3's SAC critic update; actor and alpha frozen",
        "oracle_id": entry.id,
        "parent": {"folder": str(parent.folder.resolve()), "zoo_sha256": file_sha256(parent.folder / ZOO_FILE),
                   "oracle_path": entry.path, "oracle_sha256": entry.sha256,
                   **({"refit": parent.meta["refit"]} if isinstance(parent.meta.get("refit"), dict) else {})},
        "rollouts": sources,
        "steps": config.steps,
        "batch_size": batch,
        "online_share": fit.online_share,
        "online_rows_per_batch": fit.online_rows(),
        "seed": config.seed,
        "config": config.to_dict(),
        "sac": {"lr": sac["lr"], "gamma": sac["gamma"], "tau": sac["tau"],
                "target_update_interval": sac["target_update_interval"], "alpha": entropy_coefficient(model),
                "optimizer": "Adam on the critics, fresh state" + (" (fused)" if sac["optimizer_kwargs"] else ""),
                "loss": "0.5 * sum_i MSE(Q_i(s,a), y) (SB3's critic loss)", "frozen": ["actor", "log_ent_coef"],
                "sampling": f"each batch: {fit.online_rows()} rows uniformly from the online episodes, the rest uniformly "
                            "from the rollouts (with replacement)"},
        "online": None if online_record is None else {**online_record, "seed_offset": ONLINE_SEED_OFFSET,
                                                      "collected": "up front, by the frozen actor"},
        "heldout": {**heldout_record, "seed_offset": HELDOUT_SEED_OFFSET},
        "td_error": {"definition": TD_DEFINITION, "noise_seed": td_seed,
                     **{name: {"before": before[name]["mean"], "after": after[name]["mean"],
                               "before_per_critic": before[name]["per_critic"], "after_per_critic": after[name]["per_critic"],
                               "transitions": before[name]["transitions"]} for name in sets}},
        "critic_loss": {"first": losses[0] if losses else None, "last_100_mean": float(np.mean(tail)) if tail else None},
        "seconds": {"collect": round(collect_s, 3), "td_error": round(td_s, 3), "fit": round(fit_s, 3),
                    "total": round(time.perf_counter() - t_start, 3)},
        "steps_per_second": round(config.steps / fit_s, 1) if fit_s > 0 else None,
        "utc": _utc_now(),
        "versions": _versions(),
    }
    return record, model, entry, parent_model


def _write_zoo(parent: Zoo, out: Path, record: dict[str, Any], model: Any, entry: ZooEntry,
               parent_model: dict[str, Any], say: Notify) -> RefitResult:
    """Write the new zoo folder (module doc) through a temporary folder; returns it loaded back."""
    from pplkit.oracle.zoo_models import load_oracle

    new_rel = _refit_path(entry, {e.path for e in parent.entries})
    with _folder_via_temp(out) as tmp:
        copied: set[str] = set()
        for e in parent.entries:  # every behaviour checkpoint (the oracle's too, where a milestone shares it)
            if e is entry or e.path in copied:
                continue
            dst = tmp / e.path
            dst.parent.mkdir(parents=True, exist_ok=True)
            shutil.copyfile(parent.checkpoint_path(e, verify=False), dst)
            if file_sha256(dst) != e.sha256:
                raise PplkitError(f"checkpoint {e.path} of zoo {parent.folder} changed while it was copied",
                                  "restore the zoo folder and run the refit again")
            copied.add(e.path)
        sha = write_refit_checkpoint(parent.checkpoint_path(entry), tmp / new_rel, model, parent_model)
        record = {**record, "checkpoint": new_rel, "checkpoint_sha256": sha}
        entries = [dataclasses.replace(e, path=new_rel, sha256=sha) if e is entry else e for e in parent.entries]
        for name in ("evals.jsonl",):
            if (parent.folder / name).is_file():
                shutil.copyfile(parent.folder / name, tmp / name)
        meta = {k: v for k, v in parent.meta.items() if k != "refit"}
        meta["refit"] = record
        write_zoo(Zoo(folder=tmp, entries=entries, env=parent.env, seed=parent.seed, meta=meta))
        load_oracle(tmp)  # the new zoo loads as any zoo (paths inside, sha256s match)
    say(f"wrote {out}: oracle {entry.id} → {new_rel}")
    return RefitResult(zoo=load_zoo(out), record=record)


__all__ = ["MAX_REFIT_STEPS", "RefitConfig", "RefitResult", "check_refit_output", "is_refit_zoo", "refit_summary",
           "refit_zoo", "sac_settings", "write_refit_checkpoint"]
