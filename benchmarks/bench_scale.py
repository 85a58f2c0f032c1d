"""Scale: one refinement iteration over 10^4 and 10^5 particles, time and peak memory.

Run from the repository root:

    python benchmarks/bench_scale.py [--sizes 10000 100000] [--work DIR]

For each size it simulates (once, kept in ``--work``) that many 64-px particles of the
shipped CFTR map (SNR 0.05, CTF 1-3 µm, origins ±3 px), then runs ``cryoalign refine
--max-iter 1`` (the global iteration: HEALPix 15° x origins, then local passes) from
the truth low-passed to 40 Å in its own process. Printed per size: wall time, CPU
seconds, peak RSS, seconds per 1,000 particles, and the growth of time and memory
relative to the smallest size (linear time means a time ratio equal to the size ratio;
out-of-core means flat memory). Particles are read from the memory-mapped stack chunk
by chunk, so memory should not grow with N beyond the per-particle pose arrays
(~100 bytes each).
"""

from __future__ import annotations

import argparse
import shutil
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

from measure import LAST_CPU_SECONDS, run_measured, simulate_spa, spa_workspace  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[10000, 100000])
    ap.add_argument("--work", type=Path, default=None, help="keep the data here (default: temp)")
    ap.add_argument("--refine-args", default="--threads 2", help="extra cryoalign refine options")
    args = ap.parse_args()
    work, cli, env = spa_workspace(args.work, "bench_scale_", ROOT)
    rows = []
    for n in args.sizes:
        sim = f"sim_{n}"
        simulate_spa(work, sim, n, 0.05, cli, env, seed=3)
        out = work / f"refine_{n}"
        shutil.rmtree(out, ignore_errors=True)
        wall, rss = run_measured(cli + ["refine", "--particles", f"{sim}/particles.star",
                                        "--reference", "start40.mrc", "--out", out.name,
                                        "--max-iter", "1"] + args.refine_args.split(),
                                 work, env)
        rows.append((n, wall, LAST_CPU_SECONDS[0], rss))
    n0, w0, c0, r0 = rows[0]
    print("# one refinement iteration (--max-iter 1), 64 px, SNR 0.05; "
          f"refine options: {args.refine_args}")
    print(f"{'particles':>10}{'wall s':>10}{'CPU s':>10}{'peak MiB':>10}{'s/1k':>8}"
          f"{'N ratio':>9}{'time ratio':>11}{'CPU ratio':>10}{'RSS ratio':>10}")
    for n, wall, cpu, rss in rows:
        print(f"{n:>10d}{wall:>10.1f}{cpu:>10.1f}{rss:>10.0f}{1000 * wall / n:>8.2f}{n / n0:>9.1f}"
              f"{wall / w0:>11.2f}{cpu / c0:>10.2f}{rss / r0:>10.2f}")
    print(f"data kept in {work}")


if __name__ == "__main__":
    main()
