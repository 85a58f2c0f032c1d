"""Stacks of small matrix products on every core, without BLAS's own threads.

The local search scores each particle against its own candidate projections: one small GEMM
per particle (its shifts x its candidates, over a few thousand coefficients). A
multithreaded BLAS splits each of those small products across its threads, which then wait
for one another in lockstep; when another process holds a core, every product waits for a
descheduled thread. Measured with OpenBLAS on 2 cores, ``(128, 49, 4600) @ (128, 4600, 30)``
float32: 63 GFLOP/s on a free machine, 0.9 GFLOP/s with one core busy elsewhere. Here the
stack is split across a pool of Python threads (numpy releases the GIL in ``matmul``), each
running single-threaded BLAS: 68 and 16 GFLOP/s on the same two machines' states. Each
product is computed whole by one single-threaded BLAS call, so the result does not depend
on the number of cores or workers (a multithreaded BLAS's does, in the last bits).
"""

from __future__ import annotations

import os
from concurrent.futures import ThreadPoolExecutor
from functools import lru_cache
from typing import Any

import numpy as np

#: Stacks with fewer matrices per worker than this run in the calling thread.
MIN_PER_WORKER = 8


def usable_cores() -> int:
    """The CPUs this process may run on (its affinity mask where the OS has one)."""
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)


@lru_cache(maxsize=1)
def _pool() -> tuple[ThreadPoolExecutor, Any]:
    """The worker threads (one per usable core) and the BLAS thread controller, made once."""
    from threadpoolctl import ThreadpoolController
    return ThreadPoolExecutor(usable_cores(), thread_name_prefix="cryoalign-gemm"), ThreadpoolController()


def stacked_matmul(a: np.ndarray, b: np.ndarray, workers: int | None = None) -> np.ndarray:
    """``np.matmul(a, b)`` for stacks ``(B, M, K) @ (B, K, N) -> (B, M, N)`` with
    single-threaded BLAS, the stack split across ``workers`` threads (default: one per
    usable core, at least :data:`MIN_PER_WORKER` matrices each; module docstring)."""
    pool, controller = _pool()
    workers = min(usable_cores() if workers is None else workers, len(a) // MIN_PER_WORKER)
    with controller.limit(limits=1, user_api="blas"):
        if workers < 2:
            return np.matmul(a, b)
        out = np.empty(a.shape[:-1] + b.shape[-1:], np.result_type(a, b))
        bounds = np.linspace(0, len(a), workers + 1).astype(int)

        def part(i: int) -> None:
            rows = slice(bounds[i], bounds[i + 1])
            np.matmul(a[rows], b[rows], out=out[rows])

        list(pool.map(part, range(workers)))
    return out
