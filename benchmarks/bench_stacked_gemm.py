"""The local search's stacked GEMM: numpy's ``matmul`` (multithreaded BLAS on each small
product) against ``cryoalign.align.batched_gemm.stacked_matmul`` (the stack split over
worker threads, single-threaded BLAS), on a free machine and with ``--busy`` other
other BLAS jobs running (a second refinement on the same machine, a CI neighbour). Prints
GFLOP/s, % of the sgemm peak measured in the same state, the ratio, and peak RSS.

  python benchmarks/bench_stacked_gemm.py [--busy 0 1] [--stack 128 --shifts 49 --coefficients 4600]
"""

from __future__ import annotations

import argparse
import multiprocessing
import resource
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from measure import best_seconds, gemm_gflops  # noqa: E402

from cryoalign.align.batched_gemm import stacked_matmul  # noqa: E402


def busy_job(seconds: float) -> None:
    """Another BLAS job for ``seconds`` (a second refinement, say): stacked GEMMs with
    numpy's multithreaded BLAS, in a loop."""
    rng = np.random.default_rng(1)
    a = rng.standard_normal((32, 49, 4600)).astype(np.float32)
    b = np.swapaxes(rng.standard_normal((32, 30, 4600)).astype(np.float32), 1, 2)
    end = time.perf_counter() + seconds
    while time.perf_counter() < end:
        np.matmul(a, b)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--busy", type=int, nargs="+", default=[0, 1], help="other BLAS jobs, one state each")
    ap.add_argument("--stack", type=int, default=128)
    ap.add_argument("--shifts", type=int, default=49)
    ap.add_argument("--coefficients", type=int, default=4600, help="2 x the scored half-plane coefficients")
    ap.add_argument("--candidates", type=int, default=30)
    args = ap.parse_args()
    rng = np.random.default_rng(0)
    a = rng.standard_normal((args.stack, args.shifts, args.coefficients)).astype(np.float32)
    b = rng.standard_normal((args.stack, args.candidates, args.coefficients)).astype(np.float32)
    b = np.swapaxes(b, 1, 2)
    flop = 2.0 * args.stack * args.shifts * args.coefficients * args.candidates
    difference = float(np.max(np.abs(stacked_matmul(a, b) - np.matmul(a, b))))
    print(f"stack ({args.stack}, {args.shifts}, {args.coefficients}) @ ({args.stack}, {args.coefficients}, "
          f"{args.candidates}) float32; largest difference from np.matmul {difference:.1e} "
          "(BLAS's threading)")
    for busy in args.busy:
        spinners = [multiprocessing.Process(target=busy_job, args=(3600.0,), daemon=True)
                    for _ in range(busy)]
        for p in spinners:
            p.start()
        try:
            peak = gemm_gflops()
            numpy_rate = flop / best_seconds(lambda: np.matmul(a, b)) / 1e9
            stacked_rate = flop / best_seconds(lambda: stacked_matmul(a, b)) / 1e9
        finally:
            for p in spinners:
                p.terminate()
        print(f"{busy} other BLAS job(s): sgemm peak {peak:.1f} GFLOP/s; np.matmul {numpy_rate:.1f} GFLOP/s "
              f"({100 * numpy_rate / peak:.0f}%); stacked_matmul {stacked_rate:.1f} GFLOP/s "
              f"({100 * stacked_rate / peak:.0f}%); ratio {stacked_rate / numpy_rate:.2f}")
    print(f"peak RSS {resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024:.0f} MiB")


if __name__ == "__main__":
    main()
