"""Select particles by class, class probability or junk flag, and remove duplicate picks.

Example usage:
  cryoalign select --particles c3d/particles.star --classes 1,3 --out keep.star
  cryoalign select --particles c3d/particles.star --min-probability 0.9 --not-junk --out keep.star
  cryoalign select --particles picked.star --remove-duplicates 100 --out dedup.star

Criteria combine: a particle is kept when it passes all of those given. --min-probability
reads rlnCryoalignClassPosterior (the best class's posterior), else RELION's
rlnMaxValueProbDistribution; the output says which. --remove-duplicates DIST: of picks on one
micrograph closer than DIST Å (rlnCoordinateX/Y times the pixel size, minus the origins, as
relion_star_handler --remove_duplicates measures them) the one with the highest
rlnMaxValueProbDistribution (else the first) is kept. The output is a RELION 3.1 STAR file,
the optics table and every other column kept.
"""

from __future__ import annotations

import argparse
from pathlib import Path


def _class_list(text: str) -> tuple[int, ...]:
    try:
        classes = tuple(int(c) for c in text.split(","))
    except ValueError as err:
        raise argparse.ArgumentTypeError(f"{text!r}: expected class numbers, e.g. 1,3") from err
    if any(c < 1 for c in classes):
        raise argparse.ArgumentTypeError(f"{text!r}: class numbers start at 1")
    return classes


def add_args(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--particles", type=Path, required=True, help="RELION particles STAR")
    parser.add_argument("--classes", type=_class_list, default=None, metavar="K,K...",
                        help="keep the particles of these classes (rlnClassNumber)")
    parser.add_argument("--min-probability", type=float, default=None, metavar="P",
                        help="keep the particles whose class posterior is >= P")
    parser.add_argument("--not-junk", action="store_true",
                        help="keep the particles not flagged as junk (rlnCryoalignJunk 0)")
    parser.add_argument("--remove-duplicates", type=float, default=None, metavar="DIST_A",
                        help="of picks on one micrograph closer than this (Å), keep one")
    parser.add_argument("--coordinate-angpix", type=float, default=None, metavar="A",
                        help="pixel size of the micrographs the coordinates are in (RELION's "
                             "--image_angpix; default: the particles' image pixel size)")
    parser.add_argument("--out", type=Path, required=True, help="the selected particles STAR")


def main(args: argparse.Namespace) -> int:
    from cryoalign.runs.select_run import SelectionRule, run_select

    rule = SelectionRule(args.classes, args.min_probability, args.not_junk,
                         args.remove_duplicates, args.coordinate_angpix)
    selection = run_select(args.particles, args.out, rule)
    n, kept = len(selection.keep), int(selection.keep.sum())
    print(f"wrote {args.out}: kept {kept} of {n} particles, removed {n - kept}")
    for why, count in selection.failed.items():
        print(f"  {count} {why}")
    if selection.probability_column is not None:
        print(f"  (the class probability read from {selection.probability_column})")
    return 0
