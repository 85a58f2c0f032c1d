"""Two sessions at different noise levels in one stack: refine the merged stack (two optics
groups, sorted by group so that the first 1,000 rows are all the first session) and the
first session alone, and compare the first session's particles' errors.

Run from the repository root:

    python benchmarks/measure_sessions.py [--snr2 0.05] [--iterations 5] [--seed 11]

CFTR at 32 px (6 Å/px) with CTFs: 1,200 particles at SNR 0.1 (optics group 1) and 600 at
``--snr2`` (group 2), origins up to ±1.5 px; ``refine`` in memory from the truth low-passed
to 40 Å, given no angles or origins, ``--iterations`` iterations. Prints the median angular
error of each session's particles in each run.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import cryoalign  # noqa: E402
from cryoalign.density.phantom import load_phantom  # noqa: E402
from cryoalign.fourier.filters import fourier_crop, lowpass  # noqa: E402
from cryoalign.runs.datasets import as_picked  # noqa: E402
from cryoalign.simulate.particles2d import SPAConfig, random_particle_set, simulate_images  # noqa: E402
from cryoalign.validate.poses import evaluate_poses  # noqa: E402

DIAMETER = 170.0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--snr2", type=float, default=0.05)
    ap.add_argument("--iterations", type=int, default=5)
    ap.add_argument("--seed", type=int, default=11, help="the simulation's seed")
    ap.add_argument("--refine-seed", type=int, default=0, help="the refinements' seed")
    args = ap.parse_args()
    volume, pixel = load_phantom()
    small, pixel = fourier_crop(volume, 32), pixel * 2
    rng = np.random.default_rng(args.seed)
    sessions = ((1200, 0.1), (600, args.snr2))
    n = sum(k for k, _ in sessions)
    truth = random_particle_set(SPAConfig(n_particles=n, max_shift_px=1.5), 32, pixel, rng)
    truth = truth.replace(optics_group=np.repeat([1, 2], [k for k, _ in sessions]))
    images, start = [], 0
    for k, snr in sessions:
        images.append(simulate_images(small, truth.take(slice(start, start + k)), snr, rng)[0])
        start += k
    stack = np.concatenate(images)
    first = np.arange(sessions[0][0])
    reference = lowpass(small, 40.0, pixel)
    runs = {"first session alone": first, "merged": np.arange(n)}
    print(f"# two sessions, CFTR 32 px: 1,200 at SNR 0.1 + 600 at SNR {args.snr2:g}; "
          f"{args.iterations} iterations, seed {args.seed}, refine seed {args.refine_seed}")
    for name, idx in runs.items():
        given = as_picked(truth.take(idx))
        result = cryoalign.refine(given, reference, images=stack[idx], diameter_angstrom=DIAMETER,
                                  max_iter=args.iterations, threads=2, seed=args.refine_seed)
        groups = np.asarray(truth.optics_group)[idx]
        line = [f"{name:<20}"]
        for g in (1, 2):
            pick = np.flatnonzero(groups == g)
            if len(pick):
                median = evaluate_poses(result.particles.take(pick), truth.take(idx[pick])).summary()[
                    "median_angular_error_deg"]
                line.append(f"session {g}: {median:.3f} deg")
        print("  ".join(line))




if __name__ == "__main__":
    main()
