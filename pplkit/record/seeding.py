"""The random streams of a recording: every episode's env seed and policy-noise generator.

Each episode draws its randomness from streams that depend only on (``seed``, policy id,
episode index within that policy): :func:`episode_streams`. So an episode's arrays do not
depend on batching, on the order episodes ran in, or on an interruption and ``--resume``.
The policy's noise is drawn from the episode's generator in fixed blocks of
:data:`NOISE_BLOCK` rows. :data:`SEEDING` names this scheme in the file's ``record_config``
and a journal's manifest (a resume must seed the same way); it is a tag, not a module path.
"""

from __future__ import annotations

import hashlib

import numpy as np
import torch

NOISE_BLOCK = 256  # noise rows drawn per call from an episode's generator (fixed: part of the stream)
SEEDING = "pplkit.record.episode_streams/1"  # stored in files: never change it for the same scheme


def _policy_key(policy_id: str) -> int:
    return int.from_bytes(hashlib.sha256(policy_id.encode("utf-8")).digest()[:4], "little")


def episode_streams(seed: int, policy_id: str, episode: int) -> tuple[int, torch.Generator]:
    """The env seed (0 ≤ s < 2³¹) and policy-noise generator of episode ``episode`` of ``policy_id``.

    A function of (seed, policy id, episode index) only, so episodes do not depend on
    batching, order, or interruptions.
    """
    state = np.random.SeedSequence(seed, spawn_key=(_policy_key(policy_id), episode)).generate_state(3, np.uint32)
    generator = torch.Generator()
    generator.manual_seed((int(state[1]) << 32) | int(state[2]))
    return int(state[0]) & 0x7FFFFFFF, generator


__all__ = ["NOISE_BLOCK", "SEEDING", "episode_streams"]
