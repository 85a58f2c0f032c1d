"""Post-processing: the mask-corrected FSC and resolution, the sharpened map, the local
resolution (as ``relion_postprocess``).

Example usage:
  cryoalign mask --map run/map.mrc --out mask.mrc --auto
  cryoalign postprocess --half1 run/half1_unfil.mrc --half2 run/half2_unfil.mrc --mask mask.mrc --out post
  cryoalign postprocess ... --out post --bfactor -80 --local-resolution

Takes the **unfiltered, unmasked** half maps (refine and sta write them as
half1_unfil.mrc and half2_unfil.mrc). Writes in OUT: postprocess.json (resolution_angstrom:
FSC 0.143 of the curve relion_postprocess uses, fsc_used: the phase-randomisation-corrected
masked FSC, unless the unmasked FSC stays above 0.143 to a later shell, when the mask cuts
density and RELION, unless given --force_mask, takes the unmasked one (--force-mask here);
the corrected, unmasked and masked resolutions beside it; relion_final_resolution_angstrom,
RELION's own rlnFinalResolution: the box over the last shell above 0.143, not interpolated;
bfactor; the mask's SHA-256),
postprocess.star (RELION's labels: --f of relion_ctf_refine and relion_motion_refine),
fsc.csv and fsc.png (unmasked, masked, phase-randomised masked and corrected FSC),
guinier.csv and guinier.png, postprocess.mrc (sharpened, FSC-weighted, low-passed at the
resolution) and postprocess_masked.mrc, central_slices.png, report.html; with
--local-resolution also local_resolution.mrc and local_resolution.png.

The B-factor (--auto-bfactor, the default) is 4 x the slope of a line through the Guinier
plot (ln mean amplitude against 1/d^2) of the FSC-weighted map, from --fit-low (10 Å) to
--fit-high (Nyquist), over the shells the weighting leaves non-zero (RELION's rule). With
fewer than 3 such shells (a map worse than about 10 Å) the map is FSC-weighted but not
sharpened (B = 0), with a warning and the reason in postprocess.json (bfactor_note).

--local-resolution measures, by default (--locres-method band), where the FSC of a band
of the two halves, its products averaged in a Gaussian window of half a wavelength about
each voxel, falls below the whole map's at its global resolution: a uniform map reads its
global resolution, and a blurred domain is told apart from sharp density beside it.
--locres-method window is RELION's --locres (FSC in soft spheres every 25 Å), whose
75-Å windows read a 15-Å domain beside 6-Å density as 9-11 Å.
"""

from __future__ import annotations

import argparse
from pathlib import Path


def add_args(parser: argparse.ArgumentParser) -> None:
    from cryoalign.validate.band_local_resolution import SMOOTHING_WAVELENGTHS
    from cryoalign.validate.local_resolution import METHODS, SAMPLING_ANGSTROM
    from cryoalign.validate.mask_correction import RANDOMISE_AT_FSC
    from cryoalign.validate.sharpening import FIT_LOW_RESOLUTION_ANGSTROM
    parser.add_argument("--half1", type=Path, required=True, help="unfiltered, unmasked half map 1 (MRC)")
    parser.add_argument("--half2", type=Path, required=True, help="unfiltered, unmasked half map 2 (MRC)")
    parser.add_argument("--mask", type=Path, required=True, help="solvent mask, values in [0, 1] "
                        "(cryoalign mask)")
    parser.add_argument("--out", type=Path, required=True, help="output folder")
    b = parser.add_mutually_exclusive_group()
    b.add_argument("--auto-bfactor", action="store_true", default=True,
                   help="fit the B-factor to the Guinier plot (the default)")
    b.add_argument("--bfactor", type=float, default=None, metavar="A2",
                   help="sharpen with this B-factor (Å², negative sharpens) instead")
    parser.add_argument("--fit-low", type=float, default=FIT_LOW_RESOLUTION_ANGSTROM, metavar="ANGSTROM",
                        help=f"lowest resolution in the B-factor fit ({FIT_LOW_RESOLUTION_ANGSTROM:g} Å)")
    parser.add_argument("--fit-high", type=float, default=None, metavar="ANGSTROM",
                        help="highest resolution in the B-factor fit (default: Nyquist)")
    parser.add_argument("--mtf", type=Path, default=None,
                        help="the detector's MTF, RELION's STAR table "
                        "(rlnResolutionInversePixel, rlnMtfValue)")
    parser.add_argument("--mtf-angpix", type=float, default=None, metavar="ANGSTROM",
                        help="the movies' pixel size the MTF is given in (default: the maps')")
    parser.add_argument("--randomise-at-fsc", type=float, default=RANDOMISE_AT_FSC,
                        help="randomise phases from where the unmasked FSC falls below this "
                        f"({RANDOMISE_AT_FSC:g})")
    parser.add_argument("--local-resolution", action="store_true", help="also a local-resolution map")
    parser.add_argument("--locres-method", choices=METHODS, default=METHODS[0],
                        help="local resolution by band correlation voxel by voxel "
                        "(band, the default) or RELION's windowed, phase-randomisation "
                        "corrected FSC (window)")
    parser.add_argument("--locres-smoothing", type=float, default=SMOOTHING_WAVELENGTHS,
                        metavar="WAVELENGTHS", help="band: the Gaussian window's standard deviation "
                        f"in wavelengths of the frequency tested ({SMOOTHING_WAVELENGTHS:g})")
    parser.add_argument("--locres-sampling", type=float, default=SAMPLING_ANGSTROM, metavar="ANGSTROM",
                        help=f"window: distance between points ({SAMPLING_ANGSTROM:g} Å)")
    parser.add_argument("--locres-radius", type=float, default=None, metavar="ANGSTROM",
                        help="window: the window's flat radius (default: half the sampling)")
    parser.add_argument("--locres-edge", type=float, default=None, metavar="ANGSTROM",
                        help="window: the window's cosine edge (default: the sampling)")
    parser.add_argument("--angpix", type=float, default=None,
                        help="pixel size in Å (default: the maps' header)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the random phases (0)")
    parser.add_argument("--force-mask", action="store_true",
                        help="report and sharpen with the corrected masked FSC even where the unmasked "
                        "FSC reaches further (RELION's --force_mask; default: the unmasked one then, "
                        "as relion_postprocess)")


def main(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from cryoalign.cli.common import progress_disabled
    from cryoalign.runs.postprocess_run import PostprocessConfig, postprocess

    config = PostprocessConfig(
        bfactor=args.bfactor, fit_low_resolution_angstrom=args.fit_low,
        fit_high_resolution_angstrom=args.fit_high,
        randomise_at_fsc=args.randomise_at_fsc, seed=args.seed, local_resolution=args.local_resolution,
        locres_method=args.locres_method, locres_smoothing_wavelengths=args.locres_smoothing,
        locres_sampling_angstrom=args.locres_sampling, locres_radius_angstrom=args.locres_radius,
        locres_edge_angstrom=args.locres_edge, detector_pixel_angstrom=args.mtf_angpix,
        force_mask=args.force_mask)
    with tqdm(desc="local resolution", unit="step", disable=progress_disabled() if args.local_resolution
              else True, leave=False) as bar:
        result = postprocess(args.half1, args.half2, args.mask, args.out, config, args.mtf, args.angpix,
                             progress=bar.update)
    s = result.summary
    used = ("corrected masked FSC 0.143" if s["fsc_used"] == "corrected" else
            "unmasked FSC 0.143: it reaches further than the corrected masked FSC, the mask cuts "
            "density (as relion_postprocess; --force-mask for the corrected one)")
    print(f"{args.out}: resolution {s['resolution_angstrom']:.2f} Å ({used}); corrected masked "
          f"{s['corrected_resolution_angstrom']:.2f} Å, unmasked {s['unmasked_resolution_angstrom']:.2f} Å, "
          f"masked {s['masked_resolution_angstrom']:.2f} Å; RELION's rlnFinalResolution "
          f"{s['relion_final_resolution_angstrom']:.2f} Å (last shell above 0.143); "
          f"B-factor {s['bfactor']:.1f} Å²{' (fitted)' if s['bfactor_fitted'] else ''}")
    if result.local is not None:
        print(f"local resolution: median {s['local_resolution']['median_angstrom']:.2f} Å inside the mask "
              f"({result.local.description}); {args.out / 'local_resolution.mrc'}")
    return 0
