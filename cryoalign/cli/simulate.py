"""Simulate particles (spa, mixture), subtomograms (subtomo) or a map alone (map), with known poses.

Example usage:
  cryoalign simulate spa --map map.mrc --out sim/ --n 5000 --snr 0.05 --seed 1
  cryoalign simulate spa --map map.mrc --out sim/ --poses given.star      # exactly these poses/CTFs
  cryoalign simulate spa --model synthetic/6msm.pdb --box 64 --angpix 3 --out sim/
  cryoalign simulate spa --map monomer.mrc --sym C4 --out c4/            # a C4 phantom
  cryoalign simulate spa --model monomer.pdb --assemble D2 --radius 25 --box 96 --angpix 2 --out d2/
  cryoalign simulate map --model synthetic/6msm.pdb --box 64 --angpix 3 \\
      --turn-domain A:1202-1450 --turn-deg 25 --out state2.mrc   # a second conformation
  cryoalign simulate subtomo --map map32.mrc --out tomo/ --n 300 --snr 0.1 \\
      --tilt-range=-60,60 --tilt-range=-45,65   # "=" because the value starts with "-"

Outputs: an MRC stack (or one MRC per subtomogram with its Fourier weight), a RELION 3.1
particles.star with the true poses, origins and CTFs, truth.mrc (the map projected, after
any --sym or --assemble) and simulation.json (seed, SNR, noise sigma). Without --snr, no
noise is added.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from cryoalign.cli import simulate_mixture
from cryoalign.cli.common import add_density_args, number_pair


def _common(p: argparse.ArgumentParser, n_default: int, shift_default: float) -> None:
    add_density_args(p)
    p.add_argument("--out", type=Path, required=True, help="output folder")
    p.add_argument("--force", action="store_true",
                   help="replace a dataset already in --out (refused otherwise)")
    p.add_argument("--n", type=int, default=n_default, help=f"number of particles ({n_default})")
    p.add_argument("--snr", type=float, default=None,
                   help="signal-to-noise ratio (signal variance over the box / noise variance); "
                        "omit for noise-free particles")
    p.add_argument("--max-shift-px", type=float, default=shift_default,
                   help=f"origins uniform in ±this many pixels per axis ({shift_default})")
    p.add_argument("--voltage-kv", type=float, default=300.0, help="voltage in kV (300)")
    p.add_argument("--cs-mm", type=float, default=2.7, help="spherical aberration in mm (2.7)")
    p.add_argument("--amplitude-contrast", type=float, default=0.1,
                   help="amplitude contrast fraction (0.1)")
    p.add_argument("--seed", type=int, default=0, help="random seed, recorded (0)")


def add_args(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="kind", required=True, metavar="KIND")
    spa = sub.add_parser("spa", help="single-particle images",
                         description="Single-particle images: projection, CTF, shift, noise.")
    _common(spa, 1000, 3.0)
    spa.add_argument("--poses", type=Path, default=None,
                     help="RELION STAR: use its poses, origins and CTFs, one image per row, as "
                          "relion_project --ang does (no rlnImageName needed; --n ignored)")
    spa.add_argument("--defocus-range", type=number_pair, default=(10000.0, 30000.0),
                     metavar="MIN,MAX", help="mean defocus range in Å (10000,30000)")
    spa.add_argument("--astigmatism", type=float, default=500.0,
                     help="maximum defocus U - V in Å (500)")
    spa.add_argument("--bfactor", type=float, default=0.0, help="CTF B-factor in Å² (0)")
    spa.add_argument("--no-ctf", action="store_true", help="do not apply the CTF")
    volume = sub.add_parser("map", help="the map alone (e.g. a conformation of a --model)",
                            description="Write the map a dataset would be simulated from: a "
                                        "--map (--sym) or a --model (--assemble, --turn-domain, "
                                        "--only-domain), as one MRC.")
    add_density_args(volume)
    volume.add_argument("--out", type=Path, required=True, help="output MRC file")
    volume.add_argument("--force", action="store_true", help="replace an existing --out")
    simulate_mixture.add_parser(sub)
    tomo = sub.add_parser("subtomo", help="subtomograms with a missing wedge",
                          description="Subtomograms: rotated, shifted maps with a missing wedge.")
    _common(tomo, 300, 2.0)
    tomo.add_argument("--tilt-range", type=number_pair, action="append", metavar="MIN,MAX",
                      help="tilt range of one tomogram in degrees; repeat for several "
                           "tomograms (default -60,60 and -45,65)")
    tomo.add_argument("--tilt-axis-deg", type=float, default=0.0,
                      help="tilt axis angle from y in the x-y plane, degrees (0: about y)")
    tomo.add_argument("--tilt-step", type=float, default=3.0,
                      help="tilt increment in degrees for the 3D CTF (3)")
    tomo.add_argument("--ctf3d", action="store_true",
                      help="apply a tilt-sampled 3D CTF instead of a binary wedge")
    tomo.add_argument("--defocus-range", type=number_pair, default=(20000.0, 40000.0),
                      metavar="MIN,MAX", help="defocus range in Å for --ctf3d (20000,40000)")


#: Simulation settings and the options that set them (for error messages).
_FLAGS = {"n_particles": "--n", "snr": "--snr", "max_shift_px": "--max-shift-px"}


def _config(make, **settings):
    """``make(**settings)``, with a refused setting reported by its command-line option."""
    from cryoalign.io.errors import InputError
    try:
        return make(**settings)
    except ValueError as err:
        text = str(err)
        for name, flag in _FLAGS.items():
            if text.startswith(name + " "):
                text = flag + text[len(name):]
        raise InputError(text) from err


def dataset_from_args(args: argparse.Namespace) -> dict:
    """Write the dataset the parsed ``simulate`` arguments ask for; return its record
    (``simulation.json``'s contents)."""
    from cryoalign.cli.common import load_density
    from cryoalign.io.errors import InputError
    from cryoalign.io.relion import read_poses
    from cryoalign.runs.datasets import write_spa_dataset, write_subtomo_dataset
    from cryoalign.simulate.particles2d import SPAConfig
    from cryoalign.simulate.subtomograms import SubtomoConfig
    from cryoalign.types import TiltGeometry
    if (args.out / "particles.star").exists() and not args.force:
        raise InputError(f"{args.out}: already holds a dataset (particles.star); expected a new "
                         "folder, or --force to replace it")
    volume, pixel, source = load_density(args)
    optics = dict(voltage_kv=args.voltage_kv, cs_mm=args.cs_mm,
                  amplitude_contrast=args.amplitude_contrast)
    if args.kind == "spa":
        given = (read_poses(args.poses, pixel, volume.shape[0]) if args.poses is not None
                 else None)
        config = _config(SPAConfig, n_particles=len(given) if given is not None else args.n,
                         snr=args.snr, max_shift_px=args.max_shift_px,
                         defocus_range_angstrom=args.defocus_range,
                         astigmatism_angstrom=args.astigmatism, bfactor_angstrom2=args.bfactor,
                         apply_ctf=not args.no_ctf, seed=args.seed, **optics)
        record = write_spa_dataset(args.out, volume, pixel, config, given, source)
    else:
        ranges = args.tilt_range or [(-60.0, 60.0), (-45.0, 65.0)]
        tilts = tuple(TiltGeometry(lo, hi, args.tilt_axis_deg, args.tilt_step if args.ctf3d else 0.0)
                      for lo, hi in ranges)
        config = _config(SubtomoConfig, n_particles=args.n, snr=args.snr,
                         max_shift_px=args.max_shift_px, tomograms=tilts, ctf_3d=args.ctf3d,
                         defocus_range_angstrom=args.defocus_range, seed=args.seed, **optics)
        record = write_subtomo_dataset(args.out, volume, pixel, config, source)
    return record


def write_density(args: argparse.Namespace) -> int:
    """``simulate map``: write the density the arguments describe to ``--out``."""
    from cryoalign.cli.common import load_density
    from cryoalign.io.errors import InputError
    from cryoalign.io.mrc import write_map
    if args.out.exists() and not args.force:
        raise InputError(f"{args.out}: already exists; expected a new file, or --force to replace it")
    volume, pixel, source = load_density(args)
    write_map(args.out, volume, pixel)
    print(f"wrote {args.out}: {volume.shape[0]} px, {pixel:g} Å/px, from {source}")
    return 0


def main(args: argparse.Namespace) -> int:
    if args.kind == "map":
        return write_density(args)
    if args.kind == "mixture":
        return simulate_mixture.main(args)
    record = dataset_from_args(args)
    pixel = record["pixel_size_angstrom"]
    print(f"wrote {record['n_particles']} {args.kind} particles ({record['box_size']} px, "
          f"{pixel:g} Å/px, SNR {record['snr']}, seed {record['seed']}) to {args.out}/")
    return 0
