"""The dask backend: the same refinement in process, on 1 and on 2 dask workers.

Run from the repository root:

    python benchmarks/bench_dask.py [--n 2000] [--snr 0.05] [--max-iter 2] [--work DIR]

It simulates ``--n`` particles from the shipped CFTR map (64 px, 3 Å/px, defocus 1-3 µm,
origins up to ±3 px), writes the truth low-passed to 40 Å as the start, and runs
``cryoalign refine --max-iter 2`` three times in its own process: in process (the
default, BLAS and numba free to use every core), ``--workers 1`` and ``--workers 2``
(LocalCluster, single-threaded worker processes). It prints wall time, CPU seconds
(user + system of the run and its waited-for children, the workers included), peak RSS
(``wait4``: the largest single process) and the peak summed RSS of the process tree
(sampled every 0.2 s with psutil), the speed-up over ``--workers 1`` and over the
in-process run, and how many of the final poses and origins differ from the in-process
run (and the largest map difference).
"""

from __future__ import annotations

import argparse
import os
import shutil
import sys
import threading
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

from measure import LAST_CPU_SECONDS, run_measured, simulate_spa, spa_workspace  # noqa: E402

from cryoalign.io.mrc import read_map  # noqa: E402
from cryoalign.io.rundir import load_state  # noqa: E402


class TreeRSS:
    """Peak summed RSS (MiB) of the process whose command line holds ``marker`` and its
    descendants, sampled in a thread."""

    def __init__(self, marker: str, period: float = 0.2):
        self.marker, self.period, self.peak = marker, period, 0.0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        import psutil
        root = None
        while not self._stop.is_set():
            try:
                if root is None:
                    root = next((p for p in psutil.process_iter(["cmdline"])
                                 if self.marker in " ".join(p.info["cmdline"] or [])), None)
                if root is not None:
                    procs = [root] + root.children(recursive=True)
                    total = 0
                    for p in procs:
                        try:
                            total += p.memory_info().rss
                        except psutil.Error:
                            pass
                    self.peak = max(self.peak, total / 2 ** 20)
            except psutil.Error:
                root = None
            self._stop.wait(self.period)

    def __enter__(self):
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        self._thread.join()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--n", type=int, default=2000)
    ap.add_argument("--snr", type=float, default=0.05)
    ap.add_argument("--max-iter", type=int, default=2)
    ap.add_argument("--diameter", type=float, default=160.0)
    ap.add_argument("--work", type=Path, default=None, help="keep the runs here (default: temp)")
    args = ap.parse_args()
    work, cli, env = spa_workspace(args.work, "bench_dask_", ROOT)
    simulate_spa(work, "sim", args.n, args.snr, cli, env)
    runs = [("in process", "serial", []), ("--workers 1", "dask1", ["--workers", "1"]),
            ("--workers 2", "dask2", ["--workers", "2"])]
    rows = []
    for label, folder, extra in runs:
        shutil.rmtree(work / folder, ignore_errors=True)
        marker = f"--out {work / folder}"
        with TreeRSS(marker) as tree:
            wall, rss = run_measured(cli + ["refine", "--particles", "sim/particles.star",
                                            "--reference", "start40.mrc", "--out", str(work / folder),
                                            "--diameter", str(args.diameter), "--max-iter",
                                            str(args.max_iter)] + extra, work, env)
        state = load_state(work / folder / "iterations" / f"it_{args.max_iter:03d}" / "state.npz")
        rows.append({"run": label, "wall_s": wall, "cpu_s": LAST_CPU_SECONDS[0], "peak_rss_mib": rss,
                     "tree_rss_mib": tree.peak, "state": state,
                     "map": read_map(work / folder / "map.mrc")[0]})
    base, one = rows[0], rows[1]
    print(f"# dask backend benchmark: {args.n} particles, 64 px, 3 Å/px, SNR {args.snr}, "
          f"--max-iter {args.max_iter}; {os.cpu_count()} cores; {time.strftime('%Y-%m-%d %H:%M')}")
    print(f"{'run':<14}" + "".join(f"{c:>14}" for c in ["wall s", "CPU s", "peak MiB", "tree MiB",
                                                         "vs workers 1", "vs in-proc",
                                                         "poses differ", "origins diff",
                                                         "map max|d|"]))
    for r in rows:
        a, b = base["state"], r["state"]
        poses = int(np.any(a.rotations != b.rotations, axis=(1, 2)).sum())
        origins = int(np.any(a.origins_px != b.origins_px, axis=1).sum())
        dmap = float(np.abs(base["map"] - r["map"]).max() / np.abs(base["map"]).max())
        print(f"{r['run']:<14}{r['wall_s']:>14.1f}{r['cpu_s']:>14.1f}{r['peak_rss_mib']:>14.0f}"
              f"{r['tree_rss_mib']:>14.0f}{one['wall_s'] / r['wall_s']:>13.2f}x"
              f"{base['wall_s'] / r['wall_s']:>13.2f}x{poses:>14d}{origins:>14d}{dmap:>14.2e}")
    print(f"poses compared over all {len(base['state'].rotations)} particles after iteration "
          f"{args.max_iter}; map max|d| relative to max|map|; runs kept in {work}")


if __name__ == "__main__":
    main()
