"""Seeded random draws keyed by recorded step, so that batching never changes a number.

The critic pass samples actions per step (V(s) needs N actions a_i ~ π*(·|s); the KL of
non-``sac`` kinds M samples). Each draw comes from a generator seeded by the user's seed, a
stream id and the step's page (:data:`NOISE_PAGE_STEPS` steps a page), so step t gets the
same noise whether it is evaluated alone, in one big batch, or in a chunk on another
machine, and a per-segment recomputation reproduces the pass bit for bit.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:  # torch is imported where draws are made: the critic's settings read NOISE_PAGE_STEPS without it
    import torch

# Random-stream ids under the user's seed (numpy SeedSequence([seed, stream, page])).
STREAM_VALUE_ACTIONS = 2
STREAM_KL = 3
# Steps per noise page: draws are generated page by page from a generator seeded by the page.
NOISE_PAGE_STEPS = 64

class StepNoise:
    """Random draws for recorded steps, a pure function of (seed, stream, step row).

    Rows are grouped in pages of :data:`NOISE_PAGE_STEPS`; page p is drawn from its own
    ``torch.Generator`` seeded by ``SeedSequence([seed, stream, p])`` (never torch's global
    RNG). So step t gets the same ``(samples, act_dim)`` draws however steps are batched,
    deduplicated or repeated — the per-step pass and a per-segment recomputation agree.
    """

    def __init__(self, seed: int, stream: int, samples: int, act_dim: int, distribution: str = "normal",
                 keys: np.ndarray | None = None) -> None:
        if distribution not in ("normal", "uniform"):
            raise ValueError(f"unknown distribution {distribution!r}")
        self.seed, self.stream, self.samples, self.act_dim = int(seed), int(stream), int(samples), int(act_dim)
        self.distribution = distribution
        # keys (T,) int64 ≥ 0: step row t draws as step keys[t] (a teacher's query keyed by the
        # steps' ids elsewhere); None: as itself.
        self.keys = None if keys is None else np.asarray(keys, dtype=np.int64)
        self._cache: dict[int, torch.Tensor] = {}

    def _page(self, page: int) -> torch.Tensor:
        import torch

        cached = self._cache.get(page)
        if cached is not None:
            return cached
        state = np.random.SeedSequence([self.seed, self.stream, page]).generate_state(1, dtype=np.uint64)[0]
        gen = torch.Generator().manual_seed(int(state))
        shape = (NOISE_PAGE_STEPS, self.samples, self.act_dim)
        draw = torch.randn(shape, generator=gen) if self.distribution == "normal" else torch.rand(shape, generator=gen)
        if len(self._cache) >= 4:  # batches walk the steps in order: a few pages suffice
            self._cache.pop(next(iter(self._cache)))
        self._cache[page] = draw
        return draw

    def draw(self, steps: np.ndarray) -> torch.Tensor:
        """Draws for step rows ``steps (n,)``: (n, samples, act_dim) float32 (of ``keys[steps]`` when keyed)."""
        import torch

        steps = np.asarray(steps, dtype=np.int64)
        if self.keys is not None:
            steps = self.keys[steps]
        pages, inverse = np.unique(steps // NOISE_PAGE_STEPS, return_inverse=True)
        stacked = torch.cat([self._page(int(p)) for p in pages]) if len(pages) > 1 else self._page(int(pages[0]))
        rows = torch.from_numpy(inverse.reshape(-1) * NOISE_PAGE_STEPS + steps % NOISE_PAGE_STEPS)
        return stacked[rows]
