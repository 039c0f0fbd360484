"""What the compiled CPU kernels (:mod:`.zncc_cpu`, :mod:`.warping_cpu`, :mod:`.layers_cpu`)
share: numpy views of tensors, and running a kernel over slices on torch's thread count.

The kernels are numba functions that release the GIL, so Python threads run them in
parallel; numba's own threading layer fought torch's OpenMP for the cores. Each slice's
output is its own, so results do not depend on the thread count.
"""
from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor

import numpy as np
import torch


def to_numpy(x: torch.Tensor) -> np.ndarray:
    """A float32, C-contiguous numpy view (or copy) of ``x``."""
    return x.detach().float().contiguous().numpy()


def thread_slices(n: int) -> list[slice]:
    """``range(n)`` cut into at most torch's thread count of contiguous slices."""
    return [slice(int(p[0]), int(p[-1]) + 1) for p in np.array_split(np.arange(n), min(torch.get_num_threads(), n))]


def run_threads(kernel, jobs: list[tuple]) -> None:
    """``kernel(*job)`` for every job, on torch's thread count of Python threads."""
    threads = min(torch.get_num_threads(), len(jobs))
    if threads <= 1:
        for job in jobs:
            kernel(*job)
        return
    with ThreadPoolExecutor(threads) as pool:
        list(pool.map(lambda job: kernel(*job), jobs))
