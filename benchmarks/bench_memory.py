"""Memory budget: peak RSS of one refinement iteration against ``--memory-budget``.

Run from the repository root:

    python benchmarks/bench_memory.py [--n 2000] [--n-sub 200] [--work DIR]

It simulates 64-px particles of the shipped CFTR map (SNR 0.05, as the refinement
benchmark) and 32³ subtomograms (6 Å/px, ±60° wedge), then runs one iteration of
``cryoalign refine`` / ``cryoalign sta`` (``--max-iter 1``, the global iteration) in its
own process for each budget: the smallest the model accepts, and 1.25x, 1.5x and 2x
that. Printed per run: the budget, the chunk size it chose (from ``run.log``), the
model's predicted peak, the measured peak RSS and its ratio to the budget (at most 1
when the model holds), and the wall time. A run with a fixed ``--chunk-size 8`` gives
the measured floor beside them.
"""

from __future__ import annotations

import argparse
import re
import shutil
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

from measure import run_measured, simulate_spa, spa_workspace  # noqa: E402

from cryoalign.refinement.config import RefineConfig  # noqa: E402
from cryoalign.refinement.memory import bytes_per_particle, estep_base_bytes, mstep_bytes  # noqa: E402

MIB = 2 ** 20


def smallest_budget(config: RefineConfig, box: int, pixel: float, ndim: int) -> float:
    """The smallest budget the model accepts (bytes)."""
    return max(mstep_bytes(config, box, pixel, ndim),
               estep_base_bytes(config, box, pixel, ndim) + bytes_per_particle(config, box, pixel, ndim))


def predicted_peak(config: RefineConfig, box: int, pixel: float, ndim: int, chunk: int) -> float:
    return max(mstep_bytes(config, box, pixel, ndim),
               estep_base_bytes(config, box, pixel, ndim)
               + chunk * bytes_per_particle(config, box, pixel, ndim))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--n", type=int, default=2000, help="particle images")
    ap.add_argument("--n-sub", type=int, default=200, help="subtomograms")
    ap.add_argument("--work", type=Path, default=None, help="keep the data here (default: temp)")
    args = ap.parse_args()
    work, cli, env = spa_workspace(args.work, "bench_memory_", ROOT)
    simulate_spa(work, "sim", args.n, 0.05, cli, env)
    from cryoalign.fourier.filters import fourier_crop, lowpass
    from cryoalign.io.mrc import read_map, write_map
    volume, pixel = read_map(work / "truth.mrc")
    write_map(work / "truth32.mrc", fourier_crop(volume, 32), 2 * pixel)
    write_map(work / "start32.mrc", lowpass(fourier_crop(volume, 32), 36.0, 2 * pixel), 2 * pixel)
    if not (work / "sub" / "particles.star").exists():
        run_measured(cli + ["simulate", "subtomo", "--map", "truth32.mrc", "--out", "sub", "--n",
                            str(args.n_sub), "--snr", "0.1", "--tilt-range=-60,60", "--seed", "5"],
                     work, env)
    cases = [("refine", "sim", "start40.mrc", 64, pixel, 2, RefineConfig(threads=2)),
             ("sta", "sub", "start32.mrc", 32, 2 * pixel, 3,
              RefineConfig(threads=2, max_shift_px=2.0, finest_step_deg=1.875))]
    print("# one iteration (--max-iter 1, --threads 2) per budget; MiB")
    print(f"{'command':<8}{'budget':>9}{'chunk':>7}{'model peak':>12}{'peak RSS':>10}"
          f"{'RSS/budget':>12}{'wall s':>8}")
    for command, folder, start, box, pix, ndim, config in cases:
        low = smallest_budget(config, box, pix, ndim)
        for label, extra in [("chunk 8", ["--chunk-size", "8"])] + [
                (f"{f:.2f}x", ["--memory-budget", f"{np.ceil(f * low / 2 ** 30 * 1e4) / 1e4:.4f}"])
                for f in (1.0, 1.25, 1.5, 2.0)]:
            out = work / f"{command}_{label.replace(' ', '')}"
            shutil.rmtree(out, ignore_errors=True)
            wall, rss = run_measured(cli + [command, "--particles", f"{folder}/particles.star",
                                            "--reference", start, "--out", out.name, "--max-iter", "1",
                                            "--threads", "2"] + extra, work, env)
            found = re.search(r"chunks of (\d+) particles", (out / "run.log").read_text())
            chunk = int(found.group(1)) if found else 8
            budget = float(extra[1]) * 1024 if found else float("nan")
            model = predicted_peak(config, box, pix, ndim, chunk) / MIB
            print(f"{command:<8}{budget:>9.0f}{chunk:>7d}{model:>12.0f}{rss:>10.0f}"
                  f"{rss / budget:>12.2f}{wall:>8.1f}", flush=True)
    print(f"data kept in {work}")


if __name__ == "__main__":
    main()
