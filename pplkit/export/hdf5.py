"""``pplkit export hdf5``: one self-contained schema-v1 ``dataset`` file.

The file holds the rollouts' flat per-step arrays (``steps/*``, ``episodes/*``,
``policies/*``) and the labels (``segments/*`` — ``step_index`` is the row of a segment's
first step —, ``scores/*``, ``scores_stderr/*``, ``score_parts/*``, ``pairs/*``, ``policy_labels/*``), the root
attributes of both kinds, and ``reference_scores``. Segments stay references into the flat
steps rather than per-pair copies: 20,000 overlapping 64-step segments over 100,000 steps
would otherwise store 13× the steps (up to 64× where segments cover every window), dense
pairs many times more, while a batch of pairs is still one fancy-index gather
(``steps/observations[step_index[a][:, None] + arange(L)]``). See docs/EXPORT.md.

The per-step arrays are copied from the rollouts file block by block (an on-disk source,
hashed on the way), so exporting needs memory for the labels, not for the steps.

Frames (``frames/*`` and the root attribute ``render``) come along from an ``images`` file
(``images=``, checked against the labels' rollouts by content checksum, recorded in the
provenance as ``images``) or from the rollouts file's own ``frames/*``; every labelled
segment's steps must have frames. They are copied block by block too (16 MiB at a time).
"""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path

from pplkit.export.config import ExportConfig
from pplkit.export.frames import export_frames, frames_origin, require_cover
from pplkit.export.reference import source_reference_scores
from pplkit.export.source import ExportResult, ExportSource, load_source
from pplkit.oracle.zoo import zoo_inputs
from pplkit.storage.atomic import claim_output
from pplkit.storage.h5 import write_h5
from pplkit.storage.paths import refuse_overlap

RECORDING_ATTRS = ("record_config", "log_prob_units")


def export_hdf5(
    config: ExportConfig,
    labels: Path | str,
    out: Path | str,
    *,
    rollouts: Path | str | None = None,
    oracle: Path | str | None = None,
    oracle_policy: str = "oracle",
    images: Path | str | None = None,
    command: str | None = None,
    notify: Callable[[str], None] | None = None,
) -> ExportResult:
    """Write ``out`` (kind ``dataset``) from ``labels`` and their verified rollouts.

    ``config``: the export's options; this format reads ``reference_episodes``,
    ``reference_seed`` and ``compression``.

    ``images``: an ``images`` file (``pplkit render``) of those rollouts whose frames the
    dataset carries (``frames/*``); without it, the rollouts' own frames if they have any.
    Refused when its rollouts checksum differs or a labelled segment's steps lack frames.

    ``config.reference_episodes=None`` takes the reference scores from the rollouts' random/oracle
    episodes where present (else records 10 episodes each); ``N`` records N episodes of each.
    Oracle episodes need ``oracle`` (a zoo folder or checkpoint zip, entry ``oracle_policy``):
    a checkpoint named in the labels' provenance is never opened. ``notify`` gets a line before
    reference episodes are recorded (:func:`pplkit.export.reference.reference_scores`).
    """
    refuse_overlap({"--out": out}, {"the labels file it reads": labels, "the rollouts file it reads": rollouts,
                                    "the images file it reads": images, "the oracle it reads": zoo_inputs(oracle)})
    with claim_output(out):  # a second export of the same file fails now, not after the work
        return _export_hdf5(labels, out, rollouts, config.reference_episodes, config.reference_seed,
                            config.compression, command, oracle, oracle_policy, images, notify)


def _export_hdf5(labels: Path | str, out: Path | str, rollouts: Path | str | None, reference_episodes: int | None,
                 reference_seed: int, compression: str | None, command: str | None, oracle: Path | str | None = None,
                 oracle_policy: str = "oracle", images: Path | str | None = None,
                 notify: Callable[[str], None] | None = None) -> ExportResult:
    src = load_source(labels, rollouts, lazy=True)
    try:
        return _write_dataset(src, out, reference_episodes, reference_seed, compression, command, oracle, oracle_policy,
                              images, notify)
    finally:
        src.rollouts.close()


def _write_dataset(src: ExportSource, out: Path | str, reference_episodes: int | None, reference_seed: int,
                   compression: str | None, command: str | None, oracle: Path | str | None,
                   oracle_policy: str, images: Path | str | None = None,
                   notify: Callable[[str], None] | None = None) -> ExportResult:
    refuse_overlap({"--out": out}, {"the rollouts file the labels were made from": src.rollouts_path})
    r, lb = src.rollouts, src.labels
    frames, images_entry = export_frames(src, images)  # checked before the reference episodes are recorded
    if frames is not None:
        require_cover(frames, src, origin=frames_origin(src, images))
    ref = source_reference_scores(src, episodes=reference_episodes, seed=reference_seed, oracle=oracle,
                                  oracle_policy=oracle_policy, notify=notify)
    arrays = {**lb.to_arrays(), **r.to_arrays()}  # one policy table: the rollouts' (checked equal)
    provenance = dict(lb.provenance)
    if src.labels_path != src.rollouts_path:
        provenance["labels"] = {"path": str(src.labels_path), "content_sha256": src.labels_sha256}
    attrs = {**r.root_attrs(), **lb.root_attrs()}
    if frames is not None:
        arrays.update(frames.to_arrays())  # on-disk views: copied block by block
        attrs["render"] = frames.root_attrs()["render"]
        if images_entry is not None:
            provenance["images"] = images_entry
    # the recording's own description attributes travel with the steps they describe
    attrs.update({k: r.attrs[k] for k in RECORDING_ATTRS if k in r.attrs})
    attrs["provenance"] = json.dumps(provenance, sort_keys=True)
    attrs["reference_scores"] = json.dumps(ref, sort_keys=True)
    digest = write_h5(out, "dataset", arrays, attrs, group_attrs=lb.group_attrs(), compression=compression, command=command)
    return ExportResult(Path(out), "hdf5", lb.n_pairs, lb.n_segments,
                        {"content_sha256": digest, "steps": r.n_steps, "episodes": r.n_episodes,
                         "frames": 0 if frames is None else frames.n_frames,
                         "ref_min_score": ref.get("ref_min_score"), "ref_max_score": ref.get("ref_max_score")})
