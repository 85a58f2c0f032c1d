"""Subtomogram averaging: align subtomograms with missing wedges and average them.

Example usage:
  cryoalign sta --particles tomo/particles.star --reference start.mrc --out sta1 --diameter 150
  cryoalign sta --particles tomo/particles.star --reference start.mrc --out sta_plain --plain-cc

Reads RELION 3.1 subtomogram STAR files: rlnImageName names one 3D MRC per particle,
rlnCtfImage its Fourier weight (missing wedge or 3D CTF; full box, zero frequency at
D//2), rlnOriginX/Y/ZAngst, optics with rlnImageDimensionality 3. Scoring is the
constrained (wedge-aware) Fourier cross-correlation: the reference's energy is taken over
each particle's measured region only (Förster et al. 2008, in the Fourier form of Xu,
Beck & Alber 2012); --plain-cc normalises over the whole of Fourier space instead, for
comparison. The average divides the summed, back-rotated, weighted subtomograms by the
summed back-rotated squared weights (Wiener-regularised from the half-map FSC). Options
and outputs are those of `cryoalign refine` (3D origins in particles.star).
"""

from __future__ import annotations

import argparse

from cryoalign.cli import refine


def add_args(parser: argparse.ArgumentParser) -> None:
    refine.add_args(parser)
    parser.set_defaults(shift_range=2.0, finest_step=1.875, ctf=False)
    parser.add_argument("--plain-cc", action="store_true",
                        help="normalise the reference over all of Fourier space (not wedge-aware)")


def main(args: argparse.Namespace) -> int:
    from cryoalign.cli.common import ProgressBars
    from cryoalign.refine.driver import run_refinement

    bars = ProgressBars()
    state = run_refinement(args.particles, args.reference, args.out, refine.config_from_args(args),
                           args.resume, bars, dimensionality=3, wedge_aware=not args.plain_cc)
    bars.close()
    print(f"{args.out}: {state.iteration} iterations, half-map FSC 0.143 at "
          f"{state.resolution_angstrom:.2f} Å; average in {args.out / 'map.mrc'}")
    return 0
