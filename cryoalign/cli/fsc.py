"""Fourier shell correlation between two maps, with resolutions and a plot.

Example usage:
  cryoalign fsc half1.mrc half2.mrc                       # prints 0.5 and 0.143 resolutions
  cryoalign fsc map.mrc truth.mrc --mask-diameter 150 --png fsc.png --csv fsc.csv
"""

from __future__ import annotations

import argparse
from pathlib import Path


def add_args(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("map1", type=Path)
    parser.add_argument("map2", type=Path)
    parser.add_argument("--mask-diameter", type=float, default=None, metavar="ANGSTROM",
                        help="soft spherical mask applied to both maps (none)")
    parser.add_argument("--angpix", type=float, default=None,
                        help="pixel size in Å (default: map1's header)")
    parser.add_argument("--png", type=Path, default=None, help="write the FSC plot here")
    parser.add_argument("--csv", type=Path, default=None, help="write the FSC table here")


def main(args: argparse.Namespace) -> int:
    from cryoalign.cli.common import save_figure
    from cryoalign.fourier.filters import soft_sphere_mask
    from cryoalign.io.fsc_table import write_fsc_csv
    from cryoalign.plotting.fsc import fsc_figure
    from cryoalign.runs.inputs import read_map_pair
    from cryoalign.validate.fsc import fsc

    a, b, pixel = read_map_pair(args.map1, args.map2, args.angpix)
    mask = soft_sphere_mask(a.shape[0], 0.5 * args.mask_diameter / pixel) if args.mask_diameter else None
    curve = fsc(a, b, pixel, mask)
    print(f"FSC 0.5: {curve.resolution_angstrom(0.5):.2f} Å   "
          f"FSC 0.143: {curve.resolution_angstrom(0.143):.2f} Å")
    label = f"{args.map1.name} vs {args.map2.name}"
    if args.csv:
        write_fsc_csv(args.csv, {label: curve})
    if args.png:
        save_figure(fsc_figure({label: curve}), args.png)
    return 0
