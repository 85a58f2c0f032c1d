"""``cryoalign simulate mixture``: particles of several states (maps) plus junk, shuffled.

Example usage:
  cryoalign simulate map --model synthetic/6msm.pdb --angpix 3 --out a.mrc
  cryoalign simulate map --model synthetic/6msm.pdb --angpix 3 --turn-domain A:1202-1450 \\
      --turn-deg 25 --out b.mrc
  cryoalign simulate map --model synthetic/6msm.pdb --angpix 3 --only-domain A:389-645 --out c.mrc
  cryoalign simulate mixture --map a.mrc --map b.mrc --n 2500 2500 --junk-noise 500 \\
      --junk-protein 500 --junk-map c.mrc --snr 0.05 --out mix/ --seed 1
"""

from __future__ import annotations

import argparse
from pathlib import Path

from cryoalign.cli.common import number_pair


def add_parser(sub) -> argparse.ArgumentParser:
    """Register ``mixture`` on the ``simulate`` sub-parsers ``sub``."""
    p = sub.add_parser("mixture", help="a mixture of states plus junk (noise boxes, another protein)",
                       description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--map", type=Path, action="append", required=True, metavar="MRC",
                   help="the map of one state; repeat, once per state (same box and pixel)")
    p.add_argument("--n", type=int, nargs="+", required=True, metavar="N",
                   help="particles of each state, one count per --map")
    p.add_argument("--junk-noise", type=int, default=0, metavar="N",
                   help="noise boxes: no particle, the good particles' noise (0)")
    p.add_argument("--junk-protein", type=int, default=0, metavar="N",
                   help="images of another, smaller protein, at the good particles' noise (0)")
    p.add_argument("--junk-map", type=Path, default=None, metavar="MRC",
                   help="that protein's map (default: a blob phantom a quarter of the states' "
                        "mass, drawn from --seed)")
    p.add_argument("--out", type=Path, required=True, help="output folder")
    p.add_argument("--force", action="store_true",
                   help="replace a dataset already in --out (refused otherwise)")
    p.add_argument("--angpix", type=float, default=None,
                   help="pixel size in Å (default: the first --map's header)")
    p.add_argument("--snr", type=float, default=None,
                   help="the good particles' signal-to-noise ratio (signal variance over the box "
                        "/ noise variance); one noise sigma for every image; omit for none")
    p.add_argument("--max-shift-px", type=float, default=3.0,
                   help="origins uniform in ±this many pixels per axis (3)")
    p.add_argument("--defocus-range", type=number_pair, default=(10000.0, 30000.0),
                   metavar="MIN,MAX", help="mean defocus range in Å (10000,30000)")
    p.add_argument("--astigmatism", type=float, default=500.0,
                   help="maximum defocus U - V in Å (500)")
    p.add_argument("--bfactor", type=float, default=0.0, help="CTF B-factor in Å² (0)")
    p.add_argument("--no-ctf", action="store_true", help="do not apply the CTF")
    p.add_argument("--voltage-kv", type=float, default=300.0, help="voltage in kV (300)")
    p.add_argument("--cs-mm", type=float, default=2.7, help="spherical aberration in mm (2.7)")
    p.add_argument("--amplitude-contrast", type=float, default=0.1,
                   help="amplitude contrast fraction (0.1)")
    p.add_argument("--seed", type=int, default=0, help="random seed, recorded (0)")
    return p


def main(args: argparse.Namespace) -> int:
    from cryoalign.cli.simulate import _config
    from cryoalign.errors import InputError
    from cryoalign.io.mrc import read_map
    from cryoalign.runs.mixture_dataset import write_mixture_dataset
    from cryoalign.simulate.mixture import MixtureConfig
    from cryoalign.simulate.particles2d import SPAConfig
    if (args.out / "particles.star").exists() and not args.force:
        raise InputError(f"{args.out}: already holds a dataset (particles.star); expected a new "
                         "folder, or --force to replace it")
    if len(args.n) != len(args.map):
        raise InputError(f"--n: {len(args.n)} counts for {len(args.map)} --map: expected one "
                         "count per state")
    if args.junk_map is not None and args.junk_protein == 0:
        raise InputError("--junk-map without --junk-protein N: no junk protein to simulate")
    read = [read_map(path) for path in args.map]
    pixel = args.angpix if args.angpix is not None else read[0][1]
    if not pixel > 0:
        raise InputError(f"{args.map[0]}: header voxel size is 0; give the pixel size with --angpix")
    for path, (_, voxel) in zip(args.map, read):
        if args.angpix is None and abs(voxel - pixel) > 1e-3 * pixel:
            raise InputError(f"{path}: voxel size {voxel:g} Å: expected the first map's {pixel:g} Å")
    mixture = MixtureConfig(tuple(args.n), args.junk_noise, args.junk_protein)
    junk = None if args.junk_map is None else read_map(args.junk_map)[0]
    config = _config(SPAConfig, n_particles=mixture.total, snr=args.snr,
                     max_shift_px=args.max_shift_px, defocus_range_angstrom=args.defocus_range,
                     astigmatism_angstrom=args.astigmatism, bfactor_angstrom2=args.bfactor,
                     apply_ctf=not args.no_ctf, seed=args.seed, voltage_kv=args.voltage_kv,
                     cs_mm=args.cs_mm, amplitude_contrast=args.amplitude_contrast)
    record = write_mixture_dataset(args.out, [v for v, _ in read], pixel, mixture, config, junk,
                                   [f"map {path}" for path in args.map],
                                   "" if args.junk_map is None else f"map {args.junk_map}")
    print(f"wrote {record['n_particles']} particles ({' + '.join(map(str, args.n))} of "
          f"{len(args.map)} states, {args.junk_noise} noise boxes, {args.junk_protein} junk "
          f"protein; {record['box_size']} px, {pixel:g} Å/px, SNR {record['snr']}, seed "
          f"{record['seed']}) to {args.out}/")
    return 0
