"""Subtomogram averaging: align subtomograms with missing wedges and average them.

Example usage:
  cryoalign sta --particles tomo/particles.star --reference start.mrc --out sta1 --diameter 150
  cryoalign sta --particles tomo/particles.star --reference start.mrc --out sta_plain --plain-cc
  cryoalign sta --particles tomo/particles.star --reference start.mrc --out sta2 \\
      --tomograms tomo/tomograms.star
  cryoalign sta --particles p.star --reference start.mrc --out sta3 --tilt-range=-60,60 --tilt-axis 0
  cryoalign sta --particles tomo/particles.star --out sta4 --diameter 150   # ab initio, then averaging

Reads RELION 3.1 subtomogram STAR files: rlnImageName names one 3D MRC per particle,
rlnCtfImage its Fourier weight (missing wedge or 3D CTF; full box, zero frequency at
D//2), rlnOriginX/Y/ZAngst, optics with rlnImageDimensionality 3. In place of weight
volumes, --tomograms gives a tilt range per tomogram (a STAR table, as `cryoalign
simulate subtomo` writes: rlnTomoName or rlnMicrographName, cryoalignTiltMin,
cryoalignTiltMax, cryoalignTiltAxisAngle in degrees) and --tilt-range one for all.

Scoring is the constrained (wedge-aware) Fourier cross-correlation over the coefficients
measured in both the particle and the rotated reference (the reference's coverage: its
summed insertion weights, or --reference-weight for the starting map), each side
normalised over that region (Förster et al. 2008, in the Fourier form of Xu, Beck & Alber
2012); --plain-cc normalises over the whole of Fourier space instead, for comparison. The
average divides the summed, back-rotated, weighted subtomograms by the summed back-rotated
squared weights (Wiener-regularised from the half-map FSC). Options
and outputs are those of `cryoalign refine` (3D origins in particles.star). Without
--reference, an ab initio map from the subtomograms themselves (OUT/abinitio/, as
`cryoalign abinitio` does for them: the average of randomly rotated subtomograms, then
minibatches searched over all orientations against it with their wedges, marching to
20 Å) is low-passed to --ini-lowpass and starts both halves.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from cryoalign.cli import refine
from cryoalign.cli.common import number_pair


def add_args(parser: argparse.ArgumentParser) -> None:
    from cryoalign.refinement.config import RefineConfig
    refine.add_args(parser, RefineConfig.for_subtomograms())
    parser.add_argument("--plain-cc", action="store_true",
                        help="normalise the reference over all of Fourier space (not wedge-aware)")
    add_wedge_args(parser)
    parser.add_argument("--reference-weight", type=Path, default=None, metavar="MRC",
                        help="where the starting reference is measured in Fourier space (full "
                             "box, zero frequency at D//2, as rlnCtfImage; default: everywhere)")


def add_wedge_args(parser: argparse.ArgumentParser) -> None:
    """Where the subtomograms' wedges come from, in place of their rlnCtfImage volumes."""
    wedges = parser.add_mutually_exclusive_group()
    wedges.add_argument("--tomograms", type=Path, default=None, metavar="STAR",
                        help="tilt range per tomogram, in place of the rlnCtfImage weight volumes")
    wedges.add_argument("--tilt-range", type=number_pair, default=None, metavar="MIN,MAX",
                        help="one tilt range (degrees) for every particle, in place of rlnCtfImage")
    parser.add_argument("--tilt-axis", type=float, default=0.0, metavar="DEG",
                        help="tilt axis angle from y in the x-y plane with --tilt-range (0)")


def tilts_from_args(args: argparse.Namespace):
    """The wedges asked for on the command line (``None``: the rlnCtfImage volumes)."""
    from cryoalign.io.errors import InputError
    from cryoalign.io.tomograms import read_tomogram_table
    from cryoalign.types import TiltGeometry
    if args.tomograms is not None:
        return read_tomogram_table(args.tomograms)
    if args.tilt_range is not None:
        try:
            return TiltGeometry(*args.tilt_range, args.tilt_axis)
        except ValueError as e:
            raise InputError(f"--tilt-range {args.tilt_range[0]:g},{args.tilt_range[1]:g}: {e}") from None
    return None


def main(args: argparse.Namespace) -> int:
    from cryoalign.runs.refine_run import sta
    return refine.run_from_args(args, sta, "average", wedge_aware=not args.plain_cc,
                                tilts=tilts_from_args(args),
                                tilts_source=str(args.tomograms or "--tilt-range"),
                                reference_weight=args.reference_weight)
