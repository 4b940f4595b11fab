"""What a batch of the loader holds: its keys (:data:`BATCH_KEYS`), its fields (:data:`FIELDS`), and which
arrays of a dataset file each field reads and which stay on disk in lazy mode.

Batches are dicts of numpy arrays (``B`` pairs, ``L`` steps), keys as in :data:`BATCH_KEYS`.
Label convention: ``label = 1`` means segment ``a`` is preferred, ``0`` ``b``, ``0.5`` a tie;
``probability`` is P(a ≻ b) under the label model.
"""

from __future__ import annotations

# key: (shape, dtype, meaning). Keys ending in _a have a _b twin for segment b.
BATCH_KEYS: dict[str, tuple[str, str, str]] = {
    "obs_a": ("(B, L, obs_dim)", "float32", "observations s_t of segment a"),
    "act_a": ("(B, L, act_dim)", "float32", "actions a_t of segment a"),
    "rew_a": ("(B, L)", "float32", "rewards r_t of segment a"),
    "success_a": ("(B, L)", "bool", "info['success'] after each step (false without a success signal)"),
    "timestep_a": ("(B, L)", "int32", "t within the episode, 0-based"),
    "segment_a": ("(B,)", "int64", "row of segments/* of segment a"),
    "policy_a": ("(B,)", "int32", "behaviour policy of segment a (row of ds.policies)"),
    "score_a": ("(B,)", "float64", "score of segment a under the label's score model"),
    "log_prob_a": ("(B, L)", "float32", "policy label: log-prob of each action (nats); only with policy labels"),
    "dist_mean_a": ("(B, L, act_dim)", "float32", "policy label: action-distribution mean; only with policy labels"),
    "dist_log_std_a": ("(B, L, act_dim)", "float32", "policy label: action-distribution log-std; only with policy labels"),
    "pair": ("(B,)", "int64", "row of pairs/* of the pair"),
    "label": ("(B,)", "float32", "1 = a preferred, 0 = b preferred, 0.5 = tie"),
    "probability": ("(B,)", "float64", "P(a preferred over b) under the label model"),
    "flip_probability": ("(B,)", "float64", "probability the label flips under score noise; only where stored"),
    "image_a": ("(B, L, H, W, 3)", "uint8", "rendered RGB frame of each step's state s_t of segment a; only with frames"),
}

STEP_FIELDS = {"obs": "steps/observations", "act": "steps/actions", "rew": "steps/rewards",
                "success": "steps/success", "timestep": "steps/timestep"}
LABEL_FIELDS = {"log_prob": "policy_labels/log_prob", "dist_mean": "policy_labels/dist_mean",
                 "dist_log_std": "policy_labels/dist_log_std"}
IMAGE_FIELD = "image"
# Arrays the lazy mode leaves on disk; everything else (per episode / segment / pair) is small.
ON_DISK_PREFIXES = ("steps/", "policy_labels/log_prob", "policy_labels/dist_", "frames/image")
# Never in a batch, so never read by the loader (restoring/rendering states, Minari's s_T view).
NEVER_READ = ("steps/sim_state", "frames/final_image")
# Batch fields: a field ``f`` gives keys ``f_a`` and ``f_b``; per-pair keys are always included.
FIELDS: tuple[str, ...] = (*STEP_FIELDS, *LABEL_FIELDS, IMAGE_FIELD)

__all__ = ["BATCH_KEYS", "FIELDS", "IMAGE_FIELD", "LABEL_FIELDS", "NEVER_READ", "ON_DISK_PREFIXES", "STEP_FIELDS"]
