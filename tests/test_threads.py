"""compute_threads pins torch's and numpy's BLAS thread counts for a block and restores both."""

from __future__ import annotations

import numpy as np
import torch
from threadpoolctl import threadpool_info

from pplkit.threads import compute_threads


def _blas_threads() -> list[int]:
    np.ones((2, 2)) @ np.ones((2, 2))  # numpy's BLAS is loaded
    return [pool["num_threads"] for pool in threadpool_info() if pool["user_api"] == "blas"]


def test_the_block_runs_on_n_threads_and_the_counts_come_back():
    torch_before, blas_before = torch.get_num_threads(), _blas_threads()
    assert blas_before  # numpy links a BLAS whose pool threadpoolctl sees
    with compute_threads(1):
        assert torch.get_num_threads() == 1 and set(_blas_threads()) == {1}
    assert torch.get_num_threads() == torch_before and _blas_threads() == blas_before
    try:
        with compute_threads(1):
            raise RuntimeError("inside")
    except RuntimeError:
        pass
    assert torch.get_num_threads() == torch_before and _blas_threads() == blas_before
