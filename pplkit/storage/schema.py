"""Schema v1: every array a pplkit file may hold, with dtype, shape and meaning.

This table is the single source of truth: the writer checks arrays against it, the validator
checks files against it, and ``docs/SCHEMA.md`` documents the same names (a test keeps the
two in sync). Shapes use symbolic dimensions:

* ``T`` steps, ``E`` episodes, ``P`` behaviour policies (rollouts and dataset files);
* ``K`` segments, ``M`` pairs, ``L`` segment length (labels and dataset files);
* ``F`` rendered frames, ``H``, ``W`` their height and width in pixels (frames arrays);
* ``N`` human answers, ``Q`` ranked lists holding ``R`` segments in all (human label files);
* ``obs_dim``, ``act_dim``, ``goal_dim``, ``sim_dim`` from the stored spaces / arrays.

File kinds: ``rollouts`` (``pplkit record``), ``labels`` (``pplkit label``), ``dataset``
(``pplkit export hdf5``: rollouts + labels in one self-contained file) and ``images``
(``pplkit render``: frames of a rollouts file's steps, referring to it by content checksum).
:func:`resolve_dims` reads the sizes of the symbolic dimensions off a set of arrays' shapes.
"""

from __future__ import annotations

import dataclasses
import fnmatch
from collections.abc import Mapping

SCHEMA_VERSION = 1
FILE_KINDS = ("rollouts", "labels", "dataset", "images")

STEP_KINDS = frozenset({"rollouts", "dataset"})
LABEL_KINDS = frozenset({"labels", "dataset"})
# Rendered frames: an images file's whole content, optional in the files that carry them on.
FRAME_KINDS = frozenset({"rollouts", "dataset", "images"})
ALL_KINDS = frozenset({"rollouts", "labels", "dataset"})  # the kinds that copy policies/*

# Rows per HDF5 chunk for per-step arrays: a 64-step segment read touches at most two chunks.
STEP_CHUNK_ROWS = 256


@dataclasses.dataclass(frozen=True)
class ArraySpec:
    """One array of the schema.

    Attributes:
        name: path inside the file, ``group/array``; ``*`` matches any name (``scores/*``).
        dtype: numpy dtype name, or ``"str"`` for UTF-8 variable-length strings.
        shape: symbolic shape, e.g. ``("T", "obs_dim")``.
        units: physical units or ``"-"``.
        doc: one-line meaning.
        kinds: file kinds that hold it.
        required: whether those kinds must hold it.
        required_in: kinds that must hold it although ``required`` is false (frames: an
            ``images`` file is nothing else, the other kinds carry them optionally).
        chunk_rows: rows per HDF5 chunk; 0 = the writer's default for the array.
        compression: the compression the array always gets, when the file has none.
    """

    name: str
    dtype: str
    shape: tuple[str, ...]
    units: str
    doc: str
    kinds: frozenset[str]
    required: bool = True
    required_in: frozenset[str] = frozenset()
    chunk_rows: int = 0
    compression: str | None = None

    def is_required(self, kind: str) -> bool:
        """Whether a file of ``kind`` must hold this array."""
        return kind in self.kinds and (self.required or kind in self.required_in)

    def matches(self, name: str) -> bool:
        """True where ``name`` is this array (``*`` patterns match one path component)."""
        return fnmatch.fnmatchcase(name, self.name) and name.count("/") == self.name.count("/")


def _a(name: str, dtype: str, shape: tuple[str, ...], units: str, doc: str, kinds: frozenset[str],
       required: bool = True, *, required_in: frozenset[str] = frozenset(), chunk_rows: int = 0,
       compression: str | None = None) -> ArraySpec:
    return ArraySpec(name, dtype, shape, units, doc, kinds, required, required_in=required_in, chunk_rows=chunk_rows,
                     compression=compression)


ARRAYS: tuple[ArraySpec, ...] = (
    # ---- per step (T rows), flat and columnar: episode i is rows offset[i] : offset[i]+length[i]
    _a("steps/observations", "float32", ("T", "obs_dim"), "env units", "observation s_t the action was chosen from", STEP_KINDS),
    _a("steps/actions", "float32", ("T", "act_dim"), "env units", "action a_t sent to env.step", STEP_KINDS),
    _a("steps/rewards", "float32", ("T",), "env reward", "reward r_t returned by env.step(a_t)", STEP_KINDS),
    _a("steps/terminations", "bool", ("T",), "-", "terminated flag of env.step (true end of the MDP)", STEP_KINDS),
    _a("steps/truncations", "bool", ("T",), "-", "truncated flag of env.step (time limit)", STEP_KINDS),
    _a("steps/success", "bool", ("T",), "-", "info['success'] after the step (false where the env has none)", STEP_KINDS),
    _a("steps/episode", "int32", ("T",), "index", "episode index of the step (row of episodes/*)", STEP_KINDS),
    _a("steps/timestep", "int32", ("T",), "steps", "t within the episode, 0-based", STEP_KINDS),
    _a("steps/policy", "int32", ("T",), "index", "behaviour policy of the step (row of policies/*)", STEP_KINDS),
    _a("steps/log_prob", "float32", ("T",), "nats",
       "log-density of a_t under the distribution it was sampled from; NaN where none (deterministic)", STEP_KINDS),
    _a("steps/dist_mean", "float32", ("T", "act_dim"), "pre-tanh action units",
       "mean of the action distribution: pre-tanh mean (sac), Gaussian centre tanh(mu) (gaussian-noise); "
       "NaN where none", STEP_KINDS),
    _a("steps/dist_log_std", "float32", ("T", "act_dim"), "log pre-tanh action units",
       "log standard deviation of that Gaussian (sac: actor log-std; gaussian-noise: log sigma_n); NaN "
       "where none", STEP_KINDS),
    _a("steps/sim_state", "float64", ("T", "sim_dim"), "MuJoCo state units",
       "simulator state when s_t was observed (mj_getState; components and sizes in the root attribute "
       "sim_state); MuJoCo envs only", STEP_KINDS, required=False),
    # ---- per episode (E rows)
    _a("episodes/offset", "int64", ("E",), "row", "first row of the episode in steps/*", STEP_KINDS),
    _a("episodes/length", "int32", ("E",), "steps", "number of steps of the episode", STEP_KINDS),
    _a("episodes/policy", "int32", ("E",), "index", "behaviour policy of the episode (row of policies/*)", STEP_KINDS),
    _a("episodes/seed", "int64", ("E",), "-",
       "seed of the episode: reset(seed=) for Gymnasium envs, env.unwrapped.seed() before reset for "
       "Meta-World; -1 where none", STEP_KINDS),
    _a("episodes/return", "float64", ("E",), "env reward", "undiscounted sum of the episode's rewards", STEP_KINDS),
    _a("episodes/success", "bool", ("E",), "-", "success at any step of the episode", STEP_KINDS),
    _a("episodes/terminated", "bool", ("E",), "-", "the episode ended by termination", STEP_KINDS),
    _a("episodes/truncated", "bool", ("E",), "-", "the episode ended by truncation (time limit)", STEP_KINDS),
    _a("episodes/final_observation", "float32", ("E", "obs_dim"), "env units", "observation after the last step (s_T)", STEP_KINDS),
    _a("episodes/goal", "float32", ("E", "goal_dim"), "env units",
       "goal of the episode (Meta-World target position)", STEP_KINDS, required=False),
    # ---- per behaviour policy (P rows)
    _a("policies/id", "str", ("P",), "-", "stable policy id, e.g. sac-step120000-sr0.50", ALL_KINDS),
    _a("policies/kind", "str", ("P",), "-", "sac | gaussian-noise | random | deterministic", ALL_KINDS),
    _a("policies/checkpoint_path", "str", ("P",), "-",
       "checkpoint the policy came from ('' for random): `pplkit-data:oracles/…` for a shipped oracle (a path "
       "inside pplkit's data folder, the same in every installation), else an absolute path; "
       "`metaworld.policies:<class>` for the scripted expert", ALL_KINDS),
    _a("policies/checkpoint_sha256", "str", ("P",), "-", "SHA-256 of the checkpoint file ('' for random)", ALL_KINDS),
    _a("policies/train_step", "int64", ("P",), "env steps", "training step of the checkpoint; -1 where none", ALL_KINDS),
    _a("policies/success_rate", "float64", ("P",), "fraction",
       "measured success rate of the checkpoint (NaN where unknown): on its zoo's held-out episodes where the zoo "
       "has them (policies/success_measure)", ALL_KINDS),
    _a("policies/success_episodes", "int64", ("P",), "episodes", "episodes the success rate was measured on (0 where unknown)", ALL_KINDS),
    _a("policies/noise_sigma", "float64", ("P",), "action units", "sigma_n of gaussian-noise policies; NaN otherwise", ALL_KINDS),
    _a("policies/success_measure", "str", ("P",), "-",
       "which evaluation success_rate comes from: heldout (fresh episodes, not used to choose the checkpoint), "
       "confirmed (the episodes it was chosen on) or '' (unknown)", ALL_KINDS, required=False),
    # ---- per segment (K rows): steps episode, start .. start+length-1; never crosses an episode end
    _a("segments/episode", "int32", ("K",), "index", "episode of the segment (row of episodes/*)", LABEL_KINDS),
    _a("segments/start", "int32", ("K",), "steps", "timestep of the segment's first step within its episode", LABEL_KINDS),
    _a("segments/length", "int32", ("K",), "steps", "segment length L", LABEL_KINDS),
    _a("segments/step_index", "int64", ("K",), "row", "row of the first step in steps/* (offset[episode] + start)", LABEL_KINDS),
    _a("segments/policy", "int32", ("K",), "index", "behaviour policy of the segment (row of policies/*)", LABEL_KINDS),
    _a("scores/*", "float64", ("K",), "score units", "segment score of one score model (name = model)", LABEL_KINDS),
    _a("scores_stderr/*", "float64", ("K",), "score units",
       "Monte-Carlo standard error of that score (critic-based models)", LABEL_KINDS, required=False),
    _a("score_parts/*", "float64", ("K",), "score units",
       "additive part of a segment score, named <model>.<part> (policy-regret.advantage, .entropy, .kl, "
       ".kl_tail); a model's parts sum to scores/<model>", LABEL_KINDS, required=False),
    # ---- per pair (M rows)
    _a("pairs/a", "int64", ("M",), "index", "first segment of the pair (row of segments/*)", LABEL_KINDS),
    _a("pairs/b", "int64", ("M",), "index", "second segment of the pair (row of segments/*)", LABEL_KINDS),
    _a("pairs/score_a", "float64", ("M",), "score units", "score of segment a under the label's score model", LABEL_KINDS),
    _a("pairs/score_b", "float64", ("M",), "score units", "score of segment b under the label's score model", LABEL_KINDS),
    _a("pairs/probability", "float64", ("M",), "probability", "P(a preferred over b) under the label model", LABEL_KINDS),
    _a("pairs/label", "float32", ("M",), "-", "1 = a preferred, 0 = b preferred, 0.5 = tie", LABEL_KINDS),
    _a("pairs/flip_probability", "float64", ("M",), "probability",
       "probability that the label flips under the scores' Monte-Carlo noise", LABEL_KINDS, required=False),
    # ---- rendered frames (F rows, in step order): frame f shows the state steps/sim_state[step_index[f]]
    # One frame per chunk, always compressed: a segment reads its L frames and nothing else.
    _a("frames/image", "uint8", ("F", "H", "W", "3"), "RGB 0-255",
       "rendered view of the step's state s_t (row step_index[f] of steps/*; render settings in the root "
       "attribute render)", FRAME_KINDS, required=False, required_in=frozenset({"images"}), chunk_rows=1,
       compression="gzip"),
    _a("frames/step_index", "int64", ("F",), "row",
       "row of steps/* the frame shows, strictly increasing", FRAME_KINDS, required=False,
       required_in=frozenset({"images"})),
    _a("frames/final_image", "uint8", ("E", "H", "W", "3"), "RGB 0-255",
       "rendered view of each episode's final observation s_T (episodes/final_observation); only where "
       "every step has a frame", FRAME_KINDS, required=False, chunk_rows=1, compression="gzip"),
    # ---- per segment policy labels (optional; pplkit label --policy-labels)
    _a("policy_labels/policy", "int32", ("K",), "index",
       "behaviour policy that produced the segment (row of policies/*)", LABEL_KINDS, required=False),
    _a("policy_labels/log_prob", "float32", ("K", "L"), "nats",
       "per-step log-prob of the segment's actions (0 for pseudo labels)", LABEL_KINDS, required=False),
    _a("policy_labels/dist_mean", "float32", ("K", "L", "act_dim"), "pre-tanh action units",
       "per-step action-distribution mean (NaN for pseudo labels)", LABEL_KINDS, required=False),
    _a("policy_labels/dist_log_std", "float32", ("K", "L", "act_dim"), "log pre-tanh action units",
       "per-step action-distribution log-std (NaN for pseudo labels)", LABEL_KINDS, required=False),
    # ---- per human answer (N rows; label source "human": pplkit annotate, imports, aggregate; pplkit.human.answers)
    _a("answers/segment_a", "int64", ("N",), "index", "segment shown on the left / first (row of segments/*)",
       LABEL_KINDS, required=False),
    _a("answers/segment_b", "int64", ("N",), "index", "segment shown on the right / second (row of segments/*)",
       LABEL_KINDS, required=False),
    _a("answers/choice", "str", ("N",), "-", "a (a better) | b | equal | unsure (can't tell)", LABEL_KINDS, required=False),
    _a("answers/annotator", "str", ("N",), "-", "who answered (pplkit annotate --annotator; an import's rater id)",
       LABEL_KINDS, required=False),
    _a("answers/wall_time", "float64", ("N",), "unix seconds (UTC)", "when the answer was given; NaN where unknown",
       LABEL_KINDS, required=False),
    _a("answers/response_seconds", "float64", ("N",), "seconds",
       "time from the pair being on screen to the answer; NaN where unknown", LABEL_KINDS, required=False),
    _a("answers/pair_key", "str", ("N",), "-",
       "stable key of the pair: 'episode:start:length|episode:start:length' of a and b, or the source's pair id",
       LABEL_KINDS, required=False),
    _a("answers/source", "str", ("N",), "-", "human | import:pt | import:uni-rlhf | import:csv | ranked-list",
       LABEL_KINDS, required=False),
    _a("answers/pair", "int64", ("N",), "index",
       "row of pairs/* the answer made (-1: unsure answers, or answers another row summarises)", LABEL_KINDS, required=False),
    # ---- ranked lists (LiRE; Q lists holding R segments in all): list q is rows offset[q] .. offset[q]+length[q]-1
    _a("ranked_lists/segment", "int64", ("R",), "index", "segments of the lists, best first (row of segments/*)",
       LABEL_KINDS, required=False),
    _a("ranked_lists/offset", "int64", ("Q",), "row", "first row of list q in ranked_lists/segment", LABEL_KINDS,
       required=False),
    _a("ranked_lists/length", "int32", ("Q",), "segments", "number of segments of list q", LABEL_KINDS, required=False),
    _a("ranked_lists/rank", "int32", ("R",), "index",
       "rank of the segment in its list, 0 = best; equally good segments share a rank (pplkit label --ranked-lists)",
       LABEL_KINDS, required=False),
    _a("ranked_lists/comparisons", "int64", ("Q",), "comparisons",
       "pairwise comparisons (queries) that built list q by binary insertion", LABEL_KINDS, required=False),
)

# Root attributes every file has; others are listed in docs/SCHEMA.md per kind.
ROOT_ATTRS = ("schema_version", "kind", "pplkit_version", "created_utc", "command", "content_sha256")
STEP_ROOT_ATTRS = ("env_description", "observation_space", "action_space", "has_success")
LABEL_ROOT_ATTRS = ("provenance", "label_score", "segment_length")
# Files with frames (an images file, or a rollouts/dataset file that carries them).
FRAME_ROOT_ATTRS = ("render",)
IMAGES_ROOT_ATTRS = ("rollouts", "n_frames")


def spec_for(name: str) -> ArraySpec | None:
    """The spec of array ``name`` (``group/array``), or ``None`` if the schema has no such array."""
    for spec in ARRAYS:
        if spec.matches(name):
            return spec
    return None


def specs_for_kind(kind: str) -> tuple[ArraySpec, ...]:
    """Specs of the arrays a file of ``kind`` may hold."""
    return tuple(s for s in ARRAYS if kind in s.kinds)


def required_root_attrs(kind: str) -> tuple[str, ...]:
    """Root attributes a file of ``kind`` must have."""
    attrs = list(ROOT_ATTRS)
    if kind in STEP_KINDS:
        attrs += STEP_ROOT_ATTRS
    if kind in LABEL_KINDS:
        attrs += LABEL_ROOT_ATTRS
    if kind == "images":
        attrs += FRAME_ROOT_ATTRS + IMAGES_ROOT_ATTRS
    return tuple(attrs)


def resolve_dims(shapes: Mapping[str, tuple[int, ...]]) -> tuple[dict[str, int], list[str]]:
    """Sizes of the symbolic dimensions (``T``, ``obs_dim`` …) and every inconsistency found."""
    dims: dict[str, int] = {}
    problems: list[str] = []
    for spec in ARRAYS:
        for name in [n for n in shapes if spec.matches(n)]:
            shape = shapes[name]
            if len(shape) != len(spec.shape):
                problems.append(f"{name}: expected shape {spec.shape}, found {tuple(shape)}")
                continue
            for symbol, size in zip(spec.shape, shape):
                if symbol.isdigit():  # a fixed size (3 colour channels)
                    if size != int(symbol):
                        problems.append(f"{name}: dimension {len(dims)} is {size}, expected {symbol}")
                    continue
                if symbol in dims and dims[symbol] != size:
                    problems.append(f"{name}: dimension {symbol} is {size}, other arrays say {dims[symbol]}")
                else:
                    dims.setdefault(symbol, int(size))
    return dims, problems
