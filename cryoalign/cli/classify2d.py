"""Reference-free 2D classification: K class averages over in-plane rotations and origins.

Example usage:
  cryoalign classify2d --particles particles.star --k 50 --out class2d --diameter 160
  cryoalign classify2d --particles particles.star --k 50 --out class2d --continue

An EM over K classes x in-plane rotations x origins, as RELION's Class2D (T = 2, psi step
6 degrees, origins 5 px at 1 px, 25 iterations): classes start as averages of random subsets
of the particles (seeded), every image is scored against every class (whitened by the noise
power per shell, out to the classes' current resolution), classes are CTF-corrected Wiener
averages, and inactive classes are re-seeded (docs/classify2d.md). The search starts at the
STAR's origins. Writes into DIR: classes.mrcs, particles.star (rlnClassNumber, rlnAnglePsi,
rlnOriginX/YAngst, rlnMaxValueProbDistribution, rlnCryoalignClassPosterior), gallery.png,
metrics.json, run.log and iterations/it_NNN/ checkpoints.
"""

from __future__ import annotations

import argparse
from pathlib import Path


def add_args(parser: argparse.ArgumentParser) -> None:
    from cryoalign.refinement.classify2d import Classify2DConfig
    d = Classify2DConfig(n_classes=1, diameter_angstrom=1.0)
    parser.add_argument("--particles", type=Path, required=True, help="RELION particles STAR (2D images)")
    parser.add_argument("--k", type=int, required=True, help="number of classes (1-200)")
    parser.add_argument("--out", type=Path, required=True, help="run folder")
    parser.add_argument("--continue", dest="resume", action="store_true",
                        help="resume the run in --out from its last finished iteration")
    parser.add_argument("--diameter", type=float, default=None, metavar="ANGSTROM",
                        help="particle diameter: the disc that masks images and classes (90%% of the box)")
    parser.add_argument("--max-iter", type=int, default=d.max_iter, help=f"iterations ({d.max_iter})")
    parser.add_argument("--seed", type=int, default=d.seed, help=f"random seed, recorded ({d.seed})")
    parser.add_argument("--threads", type=int, default=d.threads, help=f"threads ({d.threads})")
    parser.add_argument("--psi-step", type=float, default=d.psi_step_deg, metavar="DEG",
                        help=f"in-plane angular step; the coarse pass takes twice it ({d.psi_step_deg:g})")
    parser.add_argument("--offset-range", type=float, default=d.offset_range_px, metavar="PX",
                        help=f"origin search range about each particle's origin ({d.offset_range_px:g})")
    parser.add_argument("--offset-step", type=float, default=d.offset_step_px, metavar="PX",
                        help=f"origin step; the coarse pass takes twice it ({d.offset_step_px:g})")


def main(args: argparse.Namespace) -> int:
    from cryoalign.cli.common import ProgressBars
    from cryoalign.runs.classify2d_run import classify2d
    bars = ProgressBars()
    result = classify2d(args.particles, args.out, n_classes=args.k, diameter_angstrom=args.diameter,
                        resume=args.resume, progress=bars, max_iter=args.max_iter, seed=args.seed,
                        threads=args.threads, psi_step_deg=args.psi_step,
                        offset_range_px=args.offset_range, offset_step_px=args.offset_step)
    bars.close()
    counts = result.class_counts
    print(f"{args.out}: {len(counts)} classes of {counts.sum()} particles (largest {counts.max()}, "
          f"{int((counts == 0).sum())} empty) in {args.out / 'classes.mrcs'}; "
          f"gallery {args.out / 'gallery.png'}")
    return 0
