"""Resume checkpoints of ``pplkit oracle train``, written and read without pickle.

A resume checkpoint ``OUT/resume/stepN-*`` holds everything a killed run needs to go on as
if it had not stopped, in formats that are read without unpickling anything:

* ``stepN-weights.pt`` — ``torch.save`` of plain tensors and dicts, read back with
  ``torch.load(weights_only=True)``: the policy's state dict (actor, critics, target
  critics), the actor, critic and entropy optimizers' state dicts and ``log_ent_coef``.
* ``stepN-state.json`` — counters (``num_timesteps``, ``_n_updates``, ``_episode_num``),
  Python ``random``'s state, numpy's global state (all but its key array), the action
  space's and the env's bit-generator states, Meta-World's ``get_checkpoint()`` (plain JSON:
  tasks as base64 strings and bit-generator dicts), the wrappers' episode counters.
* ``stepN-arrays.npz`` — torch's CPU RNG state, numpy's MT19937 key array, the last
  observation and, for envs whose whole state is a ``state`` array (Gymnasium classic
  control, e.g. Pendulum), that array.
* ``stepN-buffer.npz`` (``save_buffer``) — the filled part of SB3's replay buffer (its arrays,
  ``pos``, ``full``) and, for a :class:`pplkit.oracle.replay.DemoReplayBuffer`, its demos and
  ``demo_share``. Every ``np.load`` uses ``allow_pickle=False``.

The model is rebuilt as a fresh ``DemoSAC`` from the run's stored config and the state is
loaded into it. A checkpoint is taken between two environment steps, after the gradient step
of the last one (the callback's ``on_rollout_start``), so that nothing is pending. Where the
env's whole state is saved (``exact``), the resumed run continues the interrupted episode and
gives the same weights as an uninterrupted run, bit for bit; elsewhere (Meta-World, whose
simulator state is not saved) the interrupted episode restarts from a reset that draws from
the restored env RNG, and only that differs.
"""

from __future__ import annotations

import json
import random
from pathlib import Path
from typing import Any

import numpy as np
import torch

from pplkit.errors import PplkitError
from pplkit.oracle.checkpoint import load_plain
from pplkit.storage.atomic import atomic_output
from pplkit.storage.paths import confined

RESUME_FORMAT = 2
_BUFFER_ARRAYS = ("observations", "next_observations", "actions", "rewards", "dones", "timeouts")
_DEMO_FIELDS = ("observations", "actions", "next_observations", "dones", "rewards")
_OPTIMIZERS = {"actor_optimizer": ("actor", "optimizer"), "critic_optimizer": ("critic", "optimizer"),
               "ent_coef_optimizer": (None, "ent_coef_optimizer")}


def _optimizer(model: Any, name: str) -> Any:
    owner, attr = _OPTIMIZERS[name]
    obj = model if owner is None else getattr(model, owner)
    return getattr(obj, attr, None)


def _wrappers(env: Any) -> list[Any]:
    """The training env and every wrapper under it, outermost first."""
    chain = [env]
    while hasattr(chain[-1], "env") and chain[-1].env is not chain[-1]:
        chain.append(chain[-1].env)
    return chain


def _env_state(model: Any) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
    venv = model.get_env()
    env = venv.envs[0]
    chain = _wrappers(env)
    unwrapped = env.unwrapped
    meta: dict[str, Any] = {
        "elapsed_steps": [getattr(w, "_elapsed_steps", None) for w in chain],
        "np_random": unwrapped.np_random.bit_generator.state,
        "metaworld": None,
    }
    arrays: dict[str, np.ndarray] = {}
    try:
        meta["metaworld"] = env.get_wrapper_attr("get_checkpoint")()
    except AttributeError:
        pass
    state = getattr(unwrapped, "state", None)
    exact = meta["metaworld"] is None and isinstance(state, np.ndarray) and model._last_obs is not None
    if exact:
        arrays["env_state"] = np.array(state)
    if model._last_obs is not None:
        arrays["last_obs"] = np.asarray(model._last_obs)
        arrays["last_episode_starts"] = np.asarray(model._last_episode_starts, dtype=bool)
    meta["exact"] = bool(exact)
    return meta, arrays


def save_resume_files(model: Any, resume_dir: Path, stem: str, save_buffer: bool) -> dict[str, Any]:
    """Write ``resume_dir/stem-*`` for ``model`` (each file atomically); returns the run.json pointer."""
    from pplkit.oracle.replay import DemoReplayBuffer

    weights: dict[str, Any] = {"policy": model.policy.state_dict()}
    for name in _OPTIMIZERS:
        opt = _optimizer(model, name)
        if opt is not None:
            weights[name] = opt.state_dict()
    if getattr(model, "log_ent_coef", None) is not None:
        weights["log_ent_coef"] = model.log_ent_coef.detach().clone()
    # legacy=True is get_state's default; numpy's stub types the no-argument call as the dict form
    np_state = np.random.get_state(legacy=True)
    assert isinstance(np_state, tuple)  # the global RandomState is MT19937, whose legacy state is the tuple
    env_meta, arrays = _env_state(model)
    arrays["torch_rng"] = torch.get_rng_state().numpy()
    arrays["numpy_keys"] = np.asarray(np_state[1], dtype=np.uint32)
    state = {
        "format": RESUME_FORMAT,
        "num_timesteps": int(model.num_timesteps),
        "n_updates": int(model._n_updates),
        "episode_num": int(model._episode_num),
        "python_random": [random.getstate()[0], list(random.getstate()[1]), random.getstate()[2]],
        "numpy": {"name": np_state[0], "pos": int(np_state[2]), "has_gauss": int(np_state[3]), "cached_gaussian": float(np_state[4])},
        "action_space": model.action_space.np_random.bit_generator.state,
        "env": env_meta,
    }
    pointer: dict[str, Any] = {"format": RESUME_FORMAT, "step": int(model.num_timesteps), "weights": f"resume/{stem}-weights.pt",
                               "state": f"resume/{stem}-state.json", "arrays": f"resume/{stem}-arrays.npz", "buffer": None,
                               "exact": env_meta["exact"]}
    with atomic_output(resume_dir / f"{stem}-weights.pt") as tmp:
        torch.save(weights, tmp)
    with atomic_output(resume_dir / f"{stem}-arrays.npz") as tmp:
        with open(tmp, "wb") as fh:
            # why the ignore below: numpy's stub checks each **arrays value against allow_pickle: bool too
            np.savez(fh, **arrays)  # type: ignore[arg-type]
    if save_buffer:
        buf = model.replay_buffer
        n = buf.buffer_size if buf.full else buf.pos
        data: dict[str, np.ndarray] = {k: getattr(buf, k)[:n] for k in _BUFFER_ARRAYS if getattr(buf, k, None) is not None}
        data["capacity"] = np.array(buf.buffer_size, dtype=np.int64)
        data["pos"] = np.array(buf.pos, dtype=np.int64)
        data["full"] = np.array(buf.full, dtype=bool)
        if isinstance(buf, DemoReplayBuffer) and buf.demos is not None:
            for k in _DEMO_FIELDS:
                data[f"demo_{k}"] = buf.demos[k].cpu().numpy()
            data["demo_share"] = np.array(buf.demo_share, dtype=np.float64)
        with atomic_output(resume_dir / f"{stem}-buffer.npz") as tmp:
            with open(tmp, "wb") as fh:
                # why the ignore below: numpy's stub checks each **data value against allow_pickle: bool too
                np.savez(fh, **data)  # type: ignore[arg-type]
        pointer["buffer"] = f"resume/{stem}-buffer.npz"
    with atomic_output(resume_dir / f"{stem}-state.json") as tmp:
        tmp.write_text(json.dumps(state) + "\n")
    return pointer


def _bad(path: Path, what: str) -> PplkitError:
    return PplkitError(f"resume checkpoint {path} {what}", "start the run over with --force")


def _read_npz(path: Path) -> dict[str, np.ndarray]:
    try:
        with np.load(path, allow_pickle=False) as z:
            return {k: z[k] for k in z.files}
    except (OSError, ValueError, EOFError) as exc:
        raise _bad(path, f"cannot be read ({exc})") from exc


def check_pointer(out: Path, pointer: dict[str, Any]) -> dict[str, Path]:
    """Refuse resume pointers of older pplkit versions (their files need unpickling), pointers that leave
    the run folder (absolute, ``..``, a symlink out: refused before anything is opened) and missing files.
    Returns the files, by key, resolved inside ``out``."""
    if pointer.get("format") != RESUME_FORMAT:
        raise PplkitError(
            f"the resume checkpoint of {out} was written by an older pplkit (SB3 zip, pickled replay buffer and RNG "
            "state), which this version does not read because reading it would unpickle",
            "resume it with the pplkit version that started it, or start over with --force; its kept checkpoints "
            "and zoo.json stay usable",
        )
    keys = ("weights", "state", "arrays") + (("buffer",) if pointer.get("buffer") else ())
    files = {key: confined(out, pointer.get(key), f"resume pointer {key!r}", f"{out / 'run.json'}", f"the run folder {out}")
             for key in keys}
    for path in files.values():
        if not path.is_file():
            raise _bad(path, "is missing")
    return files


def load_resume_files(model: Any, out: Path, pointer: dict[str, Any]) -> bool:
    """Load a checkpoint written by :func:`save_resume_files` into a fresh ``model``; returns whether it is exact."""
    from pplkit.oracle.replay import DemoReplayBuffer

    files = check_pointer(out, pointer)
    wpath = files["weights"]
    try:
        weights = load_plain(wpath)
        model.policy.load_state_dict(weights["policy"])
        for name in _OPTIMIZERS:
            opt = _optimizer(model, name)
            if opt is not None and name in weights:
                opt.load_state_dict(weights[name])
        if "log_ent_coef" in weights and getattr(model, "log_ent_coef", None) is not None:
            with torch.no_grad():
                model.log_ent_coef.copy_(weights["log_ent_coef"])
    except PplkitError:
        raise
    except Exception as exc:  # noqa: BLE001 - restricted unpickler, missing keys, wrong shapes: a bad file
        raise _bad(wpath, f"does not fit this run's model ({type(exc).__name__}: {str(exc)[:200]})") from exc
    spath = files["state"]
    try:
        state = json.loads(spath.read_text())
        arrays = _read_npz(files["arrays"])
        model.num_timesteps = int(state["num_timesteps"])
        model._n_updates = int(state["n_updates"])
        model._episode_num = int(state["episode_num"])
        if pointer.get("buffer"):
            _load_buffer(model, files["buffer"], DemoReplayBuffer)
        torch.set_rng_state(torch.from_numpy(np.ascontiguousarray(arrays["torch_rng"], dtype=np.uint8)))
        n = state["numpy"]
        np.random.set_state((n["name"], arrays["numpy_keys"].astype(np.uint32), n["pos"], n["has_gauss"], n["cached_gaussian"]))
        version, internal, gauss = state["python_random"]
        random.setstate((version, tuple(internal), gauss))
        model.action_space.np_random.bit_generator.state = state["action_space"]
        return _restore_env(model, state["env"], arrays)
    except PplkitError:
        raise
    except (KeyError, TypeError, ValueError, RuntimeError) as exc:
        raise _bad(spath, f"is malformed ({type(exc).__name__}: {exc})") from exc


def _load_buffer(model: Any, path: Path, demo_cls: type) -> None:
    data = _read_npz(path)
    old = model.replay_buffer
    if "demo_share" in data:
        buf = demo_cls(old.buffer_size, old.observation_space, old.action_space, device=old.device, n_envs=old.n_envs,
                       optimize_memory_usage=old.optimize_memory_usage, handle_timeout_termination=old.handle_timeout_termination)
        buf.demos = {k: torch.as_tensor(data[f"demo_{k}"], device=old.device) for k in _DEMO_FIELDS}
        buf.demo_share = float(data["demo_share"])
        model.replay_buffer = buf
    buf = model.replay_buffer
    capacity, pos, full = int(data["capacity"]), int(data["pos"]), bool(data["full"])
    n = capacity if full else pos
    if capacity == buf.buffer_size:
        order = np.arange(n)  # the ring as it was
    else:  # --steps changed the default capacity min(1e6, steps): the rows oldest first, the newest kept
        order = (np.concatenate([np.arange(pos, capacity), np.arange(pos)]) if full else np.arange(pos))[-buf.buffer_size:]
        pos, full = len(order) % buf.buffer_size, len(order) == buf.buffer_size
    for k in _BUFFER_ARRAYS:
        if k in data:
            target = getattr(buf, k)
            if target is None or data[k].shape[1:] != target.shape[1:] or len(data[k]) != n:
                raise _bad(
                    path,
                    f"array {k} of shape {data[k].shape} does not fit the replay buffer {None if target is None else target.shape}",
                )
            target[:len(order)] = data[k][order]
    buf.pos, buf.full = pos, full


def _restore_env(model: Any, meta: dict[str, Any], arrays: dict[str, np.ndarray]) -> bool:
    venv = model.get_env()
    env = venv.envs[0]
    # a fresh model seeded its env for the first reset; the run being resumed used that seed already
    if hasattr(venv, "_seeds"):
        venv._seeds = [None] * venv.num_envs
    env.unwrapped.np_random.bit_generator.state = meta["np_random"]
    if meta.get("metaworld") is not None:
        ckpt = meta["metaworld"]
        env.get_wrapper_attr("load_checkpoint")([(ckpt[0], ckpt[1])])
    if not meta.get("exact") or "env_state" not in arrays or "last_obs" not in arrays:
        return False  # learn() resets the env (from the restored env RNG): the interrupted episode restarts
    chain = _wrappers(env)
    for wrapper, elapsed in zip(chain, meta["elapsed_steps"]):
        if elapsed is not None:
            wrapper._elapsed_steps = int(elapsed)
        if hasattr(wrapper, "needs_reset"):  # SB3's Monitor
            wrapper.needs_reset = False
        if hasattr(wrapper, "_has_reset"):  # Gymnasium's OrderEnforcing
            wrapper._has_reset = True
    env.unwrapped.state = np.array(arrays["env_state"])
    model._last_obs = np.array(arrays["last_obs"])
    model._last_original_obs = model._last_obs
    model._last_episode_starts = np.array(arrays["last_episode_starts"], dtype=bool)
    return True
