"""Pack a zoo for shipping: strip the Adam state out of its SB3 checkpoints.

An SB3 SAC zip holds ``policy.pth`` (actor, twin critics, target critics) and one state
dict per optimizer (``actor.optimizer.pth``, ``critic.optimizer.pth``,
``ent_coef_optimizer.pth``), whose Adam moments double the size. ``SAC.load`` calls
``set_parameters(exact_match=True)``, which wants every optimizer entry present, so each
one is replaced by the state dict of a *fresh* optimizer (same param groups, empty state)
instead of being deleted. A packed checkpoint loads and acts exactly like the original
(checked after writing, with pplkit's own loader, which never unpickles); further training
would restart Adam's moments. The zip's other members are copied byte for byte, unread.
"""

from __future__ import annotations

import dataclasses
import datetime as _dt
import io
import shutil
import zipfile
from pathlib import Path

import torch

from pplkit.envs import EnvDescription
from pplkit.errors import PplkitError
from pplkit.oracle.checkpoint import MAX_MEMBER_BYTES, MAX_MEMBERS, Architecture, load_plain
from pplkit.oracle.zoo import ZOO_FILE, Zoo, load_zoo, write_zoo, zoo_files
from pplkit.storage.atomic import atomic_output, output_lock, replace_folder_via_temp, temp_folder_for
from pplkit.storage.checksums import file_sha256
from pplkit.storage.paths import refuse_overlap


def _is_optimizer_member(name: str) -> bool:
    return name.endswith("optimizer.pth")


def strip_optimizer(src: Path | str, dst: Path | str, *, env: EnvDescription | None = None,
                    architecture: Architecture | None = None) -> tuple[int, int]:
    """Write ``dst``: the SB3 zip ``src`` with empty optimizer states. Returns (bytes before, after).

    ``env`` and ``architecture`` (the zoo's) are what the packed copy is checked against.
    """
    from pplkit.oracle.zoo_models import load_sac

    src, dst = Path(src), Path(dst)
    load_sac(src, env=env, architecture=architecture)  # a loadable SAC checkpoint (not a zip, a bomb, bad weights: refused)
    write_members(dst, packed_members(src))
    _check_same_policy(src, dst, env, architecture)
    return src.stat().st_size, dst.stat().st_size


def packed_members(src: Path | str) -> dict[str, bytes]:
    """The members of the SB3 zip ``src`` in their order, each optimizer state replaced by a fresh, empty one.

    The other members are the zip's bytes, unread; a zip that is no SB3 checkpoint or whose
    members are too large or too many (zip bomb guard) is refused with :class:`PplkitError`.
    """
    src = Path(src)
    with zipfile.ZipFile(src) as zin:
        names = zin.namelist()
        if "policy.pth" not in names or "data" not in names:
            raise PplkitError(f"{src} is not an SB3 checkpoint (no policy.pth / data)", "pass a zip written by pplkit oracle train")
        cap = max(MAX_MEMBER_BYTES.values())
        big = [i for i in zin.infolist() if i.file_size > cap]
        if len(names) > MAX_MEMBERS or big or sum(i.file_size for i in zin.infolist()) > 2 * cap:
            raise PplkitError(f"{src} has members too large or too many for an SB3 checkpoint",
                              "refusing to inflate it (zip bomb guard); pass a zip written by pplkit oracle train")
        members = {name: zin.read(name) for name in names}
    for name in members:
        if _is_optimizer_member(name):
            try:
                state = load_plain(members[name])
                groups = state["param_groups"]
            except Exception as exc:  # noqa: BLE001 - the restricted unpickler refused it, or it is no optimizer state
                raise PplkitError(f"{src}: member {name!r} is not a plain optimizer state ({type(exc).__name__})",
                                  "pass a zip written by pplkit oracle train") from exc
            empty = {"state": {}, "param_groups": groups}
            buf = io.BytesIO()
            torch.save(empty, buf)
            members[name] = buf.getvalue()
    return members


ZIP_DATE_TIME = (1980, 1, 1, 0, 0, 0)  # every member's timestamp: the same members make the same bytes


def write_members(dst: Path | str, members: dict[str, bytes]) -> None:
    """Write ``members`` (name → bytes, in order) as the zip ``dst``, atomically (deflated, as SB3 writes).

    Every member gets the timestamp :data:`ZIP_DATE_TIME`, so the same members give the same
    file (and sha256) whenever they are written.
    """
    dst = Path(dst)
    dst.parent.mkdir(parents=True, exist_ok=True)
    with atomic_output(dst) as tmp:
        with zipfile.ZipFile(tmp, "w", compression=zipfile.ZIP_DEFLATED) as zout:
            for name, blob in members.items():
                zout.writestr(zipfile.ZipInfo(name, date_time=ZIP_DATE_TIME), blob, compress_type=zipfile.ZIP_DEFLATED)


def _check_same_policy(original: Path, packed: Path, env: EnvDescription | None, architecture: Architecture | None) -> None:
    """Packed zip must load (pplkit's loader, no unpickling) and hold the same network weights."""
    from pplkit.oracle.zoo_models import load_sac

    with zipfile.ZipFile(original) as z:
        want = load_plain(z.read("policy.pth"))
    try:
        got = load_sac(packed, env=env, architecture=architecture).policy.state_dict()
    except PplkitError:
        packed.unlink(missing_ok=True)
        raise
    same = want.keys() == got.keys() and all(torch.equal(want[k], got[k]) for k in want)
    if not same:
        packed.unlink(missing_ok=True)
        raise PplkitError(f"packing {original} changed its weights", "report this bug; the original is untouched")


def pack_zoo(
    source: Path | str,
    out: Path | str,
    *,
    policies: list[str] | None = None,
    copy_evals: bool = True,
    force: bool = False,
) -> tuple[Zoo, dict[str, tuple[int, int]]]:
    """Copy the zoo in ``source`` to ``out`` with stripped checkpoints and a new zoo.json.

    ``policies`` (ids or aliases) selects entries; default all. Returns the new zoo and, per
    checkpoint path, (bytes before, bytes after). Source checksums are verified first. The
    zoo is written into a hidden sibling folder and renamed to ``out`` when complete
    (``force`` replaces an earlier zoo there as a whole), so ``out`` holds a whole zoo or none.
    """
    source, out = Path(source), Path(out)
    zoo = load_zoo(source)
    entries = [zoo.get(k) for k in policies] if policies else list(zoo.entries)
    entries = list(dict.fromkeys(entries))  # an alias may name an entry twice
    if not entries:
        raise PplkitError(f"zoo {zoo.folder} has no policies to pack", "finish the training run first")
    refuse_overlap({"--out": [out, temp_folder_for(out)]}, {"the zoo it packs": zoo_files(zoo)})
    check_pack_output(out, force)
    paths = {e.path: zoo.checkpoint_path(e) for e in entries}  # inside the zoo; verifies every sha256 before writing
    from pplkit.oracle.zoo_models import zoo_architecture

    architecture = zoo_architecture(zoo)
    with output_lock(out), replace_folder_via_temp(out, replace=force) as tmp:
        sizes: dict[str, tuple[int, int]] = {}
        digests: dict[str, str] = {}
        for rel, src in paths.items():
            sizes[rel] = strip_optimizer(src, tmp / rel, env=zoo.env, architecture=architecture)
            digests[rel] = file_sha256(tmp / rel)
        new_entries = [dataclasses.replace(e, sha256=digests[e.path]) for e in entries]
        meta = dict(zoo.meta)
        meta["packed"] = {
            "from": str(zoo.folder),
            "utc": _dt.datetime.now(_dt.timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ"),
            "optimizer_state": "stripped (fresh empty Adam states)",
            "source_sha256": {e.id: e.sha256 for e in entries},
        }
        if copy_evals and (zoo.folder / "evals.jsonl").is_file():
            with atomic_output(tmp / "evals.jsonl") as evals:
                shutil.copyfile(zoo.folder / "evals.jsonl", evals)
        write_zoo(Zoo(folder=tmp, entries=new_entries, env=zoo.env, seed=zoo.seed, meta=meta))  # last: the folder is complete
    return load_zoo(out), sizes


def check_pack_output(out: Path, force: bool) -> None:
    """``out`` must be absent, an empty folder, or (``force``) a folder holding a zoo; its parent must exist.

    A folder with files but no zoo.json (a half-written copy of an older pplkit, anything
    else) is refused even with ``force``: a pack replaces its ``--out`` as a whole.
    """
    if out.exists() and not out.is_dir():
        raise PplkitError(f"--out {out} is a file", "pass a folder for the packed zoo")
    if not out.parent.is_dir():
        raise PplkitError(f"folder {out.parent} does not exist", "create it first")
    if out.is_dir() and any(out.iterdir()):
        if not (out / ZOO_FILE).is_file():
            raise PplkitError(f"--out {out} holds files but no {ZOO_FILE} (a half-written zoo, or another folder)",
                              "remove it or choose a new folder: a pack replaces its --out folder as a whole")
        if not force:
            raise PplkitError(f"{out} already holds a zoo", "pass --force to replace it, or choose another folder")
