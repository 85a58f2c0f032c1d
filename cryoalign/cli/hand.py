"""Which hand: correlate a map and its mirror image with a reference after the best rotation.

Projections cannot tell a map from its mirror image, so an ab initio map may have the
wrong hand. Both MAP and its mirror (z flipped about the centre) are rotated and shifted
onto REF (global 15° search, local refinement) and compared by the normalised
correlation of the low-passed maps inside a sphere; the better hand wins.

Example usage:
  cryoalign hand abinitio.mrc --reference known.mrc                   # prints both and the verdict
  cryoalign hand abinitio.mrc --reference known.mrc --out fixed.mrc --json hand.json
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from cryoalign.errors import InputError


def add_args(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("map", type=Path, metavar="MAP")
    parser.add_argument("--reference", type=Path, required=True, metavar="REF",
                        help="a map of the same structure with the known hand (same box)")
    parser.add_argument("--out", type=Path, default=None, metavar="FLIPPED.mrc",
                        help="write MAP in the better hand, rotated and shifted onto REF")
    parser.add_argument("--angpix", type=float, default=None,
                        help="pixel size in Å (default: MAP's header)")
    parser.add_argument("--lowpass", type=float, default=20.0, metavar="ANGSTROM",
                        help="compare the maps low-passed at this resolution (20; at least 2 px)")
    parser.add_argument("--json", type=Path, default=None, metavar="PATH",
                        help="write both correlations, the rotation and the verdict here")


def main(args: argparse.Namespace) -> int:
    import time

    from cryoalign.align.map_alignment import hand_test, mirror_z, rotate_map
    from cryoalign.io.mrc import write_map
    from cryoalign.runs.inputs import read_map_pair

    a, b, pixel = read_map_pair(args.map, args.reference, args.angpix)
    if not args.lowpass > 0:
        raise InputError(f"--lowpass {args.lowpass}: expected a resolution > 0 Å")
    t0 = time.perf_counter()
    result = hand_test(a, b, pixel, args.lowpass)
    seconds = time.perf_counter() - t0
    best = result.best
    res = max(args.lowpass, 2 * pixel)
    print(f"correlation with {args.reference.name} at {res:.1f} Å: "
          f"as is {result.original.correlation:.4f}, mirrored {result.flipped.correlation:.4f}")
    which = "the mirror (flip the hand)" if result.verdict == "flipped" else "the map as it is"
    print(f"verdict: {result.verdict}: {which} matches better by {result.margin:.4f}")
    if result.margin < 0.02:
        print("warning: the margin is small; the hand is not clearly decided at this resolution")
    rot, tilt, psi = best.euler_deg
    print(f"best rotation (rot, tilt, psi) = ({rot:.2f}, {tilt:.2f}, {psi:.2f}) deg, shift "
          f"({best.shift_px[0]:.2f}, {best.shift_px[1]:.2f}, {best.shift_px[2]:.2f}) px  "
          f"[{seconds:.1f} s]")
    if args.out:
        source = mirror_z(a) if result.verdict == "flipped" else a
        write_map(args.out, rotate_map(source, best.rotation, best.shift_px), pixel)
        print(f"wrote {args.out}")
    if args.json:
        summary = {
            "map": str(args.map), "reference": str(args.reference),
            "pixel_size_angstrom": pixel, "lowpass_angstrom": res,
            "correlation_original": result.original.correlation,
            "correlation_flipped": result.flipped.correlation,
            "verdict": result.verdict, "margin": result.margin,
            "rotation_euler_deg": [float(x) for x in best.euler_deg],
            "shift_px": [float(x) for x in best.shift_px],
            "seconds": seconds,
        }
        args.json.write_text(json.dumps(summary, indent=2) + "\n", encoding="utf-8")
    return 0
