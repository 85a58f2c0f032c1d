"""A soft solvent mask from a map (as ``relion_mask_create``): low-pass, threshold, extend,
soften.

Example usage:
  cryoalign mask --map run/map.mrc --out mask.mrc --auto --lowpass 15 --extend 3 --soft-edge 6
  cryoalign mask --map run/map.mrc --out mask.mrc --threshold 0.012 --lowpass 15 --extend 3 --soft-edge 6

The map is low-passed (``--lowpass``), the voxels at or above the threshold kept (``--auto``:
0.2 x the low-passed map's maximum, keeping only regions at least 10% the size of the
largest, as refine's dynamic mask), the region grown by ``--extend`` Å (shrunk when
negative) and given a raised-cosine edge ``--soft-edge`` Å wide. Distances follow
``relion_mask_create --extend_inimask --width_soft_edge`` (which take pixels). Prints the
threshold used and the mask's share of the box.
"""

from __future__ import annotations

import argparse
from pathlib import Path


def add_args(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--map", type=Path, required=True, help="the map to mask (MRC)")
    parser.add_argument("--out", type=Path, required=True, help="the mask (MRC), values in [0, 1]")
    how = parser.add_mutually_exclusive_group(required=True)
    how.add_argument("--threshold", type=float, help="density threshold in the map's units "
                     "(relion_mask_create --ini_threshold)")
    how.add_argument("--auto", action="store_true",
                     help="threshold at 0.2 x the low-passed map's maximum; drop small regions")
    parser.add_argument("--extend", type=float, default=3.0, metavar="ANGSTROM",
                        help="grow the thresholded region by this much; negative shrinks (3 Å)")
    parser.add_argument("--soft-edge", type=float, default=6.0, metavar="ANGSTROM",
                        help="width of the raised-cosine edge (6 Å)")
    parser.add_argument("--lowpass", type=float, default=15.0, metavar="ANGSTROM",
                        help="low-pass the map first (15 Å; 0: as it is)")
    parser.add_argument("--angpix", type=float, default=None,
                        help="pixel size in Å (default: the map's header)")


def main(args: argparse.Namespace) -> int:
    import numpy as np

    from cryoalign.errors import InputError
    from cryoalign.fourier.filters import lowpass
    from cryoalign.io.mrc import read_map, write_map
    from cryoalign.reconstruct.masks import AUTO_THRESHOLD_FRACTION, MIN_REGION_FRACTION, threshold_mask

    volume, voxel = read_map(args.map)
    pixel = args.angpix or voxel
    if not pixel > 0:
        raise InputError(f"{args.map}: header voxel size is 0; give --angpix")
    if args.soft_edge < 0:
        raise InputError(f"--soft-edge {args.soft_edge}: expected a width >= 0 Å")
    if args.lowpass < 0:
        raise InputError(f"--lowpass {args.lowpass}: expected a resolution > 0 Å, or 0 for none")
    smooth = lowpass(volume, args.lowpass, pixel) if args.lowpass else np.asarray(volume, np.float32)
    threshold = AUTO_THRESHOLD_FRACTION * float(smooth.max()) if args.auto else args.threshold
    above = float(np.mean(smooth >= threshold))
    if above in (0.0, 1.0):
        raise InputError(f"{args.map}: threshold {threshold:.4g} (map {smooth.min():.4g}..{smooth.max():.4g}"
                         f"{' low-passed' if args.lowpass else ''}): expected one that leaves some voxels "
                         "in and some out")
    mask = threshold_mask(smooth, pixel, threshold, None, args.extend, args.soft_edge,
                          MIN_REGION_FRACTION if args.auto else None)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    write_map(args.out, mask, pixel)
    print(f"wrote {args.out}: threshold {threshold:.4g} ({above:.1%} of the box at or above it); "
          f"the mask's sum is {mask.mean():.1%} of the box")
    return 0
