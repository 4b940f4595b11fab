"""The one way pplkit sets the thread count of a piece of work's numerics, and restores it."""

from __future__ import annotations

import contextlib
from collections.abc import Iterator

from threadpoolctl import threadpool_limits


@contextlib.contextmanager
def compute_threads(n: int) -> Iterator[None]:
    """``with compute_threads(n): …`` runs the block on ``n`` torch threads and ``n`` BLAS threads, then restores both.

    Why the stages pin them: torch's float results depend on how a reduction is split between
    threads, so a fixed count keeps arrays identical from run to run (the determinism tests);
    the small batched forwards of recording and evaluation only lose time to intra-op threads;
    and several processes at the default counts oversubscribe the cores. The BLAS pool is
    numpy's (OpenBLAS here), which the recorder's numpy actor uses: left at its default it spun
    on the second core of this 2-core machine, 55% more CPU for a recording at the same wall
    time (``OMP_NUM_THREADS=1`` had the same effect from outside).
    """
    import torch  # here, not at import: the CLI's --help reads configs of modules that import this one

    before = torch.get_num_threads()
    torch.set_num_threads(int(n))
    try:
        with threadpool_limits(limits=int(n), user_api="blas"):
            yield
    finally:
        torch.set_num_threads(before)
