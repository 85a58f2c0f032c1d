"""Reconstruct a map from particles with known poses (gold-standard half maps and FSC).

Example usage:
  cryoalign reconstruct --particles particles.star --out map.mrc
  cryoalign reconstruct --particles relion_proj.star --out map.mrc --no-ctf --threads 2
  cryoalign reconstruct --particles sim/particles.star --out rec.mrc --truth sim/truth.mrc
  cryoalign reconstruct --particles c4/particles.star --out rec.mrc --sym C4

Reads any RELION 3.0/3.1 particles STAR (poses, origins, CTFs; rlnRandomSubset if set).
Phase-flipped images (rlnCtfDataArePhaseFlipped 1, or --phase-flipped for a STAR file
without the flag) are inserted times |CTF|, CTF-premultiplied ones
(rlnCtfDataAreCtfPremultiplied 1, or --ctf-premultiplied) as they are, each with weight
CTF^2, as relion_reconstruct does.
Writes MAP, MAP_half1.mrc, MAP_half2.mrc, MAP_fsc.csv, MAP_fsc.png (half-map FSC, and
FSC against --truth when given) and MAP.json (options, seed, resolutions).
"""

from __future__ import annotations

import argparse
from pathlib import Path

from cryoalign.cli.refine import add_ctf_flag_args
from cryoalign.errors import InputError


def add_args(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--particles", type=Path, required=True, help="RELION particles STAR")
    parser.add_argument("--out", type=Path, required=True, help="output map (MRC)")
    parser.add_argument("--ctf", action=argparse.BooleanOptionalAction, default=True,
                        help="correct for the CTF (default: --ctf)")
    parser.add_argument("--wiener", action=argparse.BooleanOptionalAction, default=True,
                        help="Wiener-filter with the half-map SSNR (default) or only divide "
                             "by the weights (--no-wiener, like relion_reconstruct)")
    parser.add_argument("--mask-diameter", type=float, default=None, metavar="ANGSTROM",
                        help="soft spherical mask for the FSC and the maps (none)")
    parser.add_argument("--truth", type=Path, default=None,
                        help="a true map: also report the FSC against it (threshold 0.5)")
    parser.add_argument("--sym", default="C1", metavar="GROUP",
                        help="point group, RELION's names and axes: C1, Cn, Dn, T, O, I (= I2), "
                             "I1-I4 (C1)")
    add_ctf_flag_args(parser)
    parser.add_argument("--threads", type=int, default=1, help="insertion threads (1)")
    parser.add_argument("--chunk-size", type=int, default=256,
                        help="particles read and inserted at a time (256)")
    parser.add_argument("--seed", type=int, default=0,
                        help="seed of the half split when rlnRandomSubset is absent (0)")


def main(args: argparse.Namespace) -> int:
    import json

    from tqdm import tqdm

    from cryoalign.cli.common import progress_disabled, save_figure, sibling
    from cryoalign.geometry.symmetry import point_group
    from cryoalign.io.fsc_table import write_fsc_csv
    from cryoalign.io.mrc import atomic_target, read_map, write_map
    from cryoalign.io.relion import check_particle_files, load_particle_images, read_particles
    from cryoalign.plotting.fsc import fsc_figure
    from cryoalign.reconstruct.pipeline import ReconstructConfig, check_usable, reconstruct_particles
    from cryoalign.validate.fsc import fsc

    symmetry = point_group(args.sym).name            # a bad name fails before any reading
    particles = read_particles(args.particles).with_ctf_flags(args.phase_flipped, args.ctf_premultiplied,
                                                              str(args.particles))
    check_usable(particles, args.seed, args.ctf, str(args.particles))
    check_particle_files(particles)           # before any insertion
    truth = None
    if args.truth is not None:
        truth, _ = read_map(args.truth)
        if truth.shape[0] != particles.box_size:
            raise InputError(f"{args.truth}: box {truth.shape[0]} differs from the particles' "
                             f"{particles.box_size} ({args.particles})")
    config = ReconstructConfig(apply_ctf=args.ctf, threads=args.threads,
                               chunk_size=args.chunk_size, wiener=args.wiener,
                               mask_diameter_angstrom=args.mask_diameter, seed=args.seed,
                               symmetry=symmetry)
    with tqdm(total=len(particles), unit="particle", desc="inserting",
              disable=progress_disabled()) as bar:
        result = reconstruct_particles(particles, lambda i: load_particle_images(particles, i),
                                       config, bar.update)
    pixel = result.pixel_size_angstrom
    args.out.parent.mkdir(parents=True, exist_ok=True)
    write_map(args.out, result.full, pixel)
    write_map(sibling(args.out, "_half1.mrc"), result.half1, pixel)
    write_map(sibling(args.out, "_half2.mrc"), result.half2, pixel)
    curves = {"half maps": result.half_fsc}
    if truth is not None:
        curves["map vs truth"] = fsc(result.full, truth, pixel)
    write_fsc_csv(sibling(args.out, "_fsc.csv"), curves)
    save_figure(fsc_figure(curves, title=str(args.out.name)), sibling(args.out, "_fsc.png"))
    summary = {"particles": str(args.particles), "n_particles": len(particles),
               "pixel_size_angstrom": pixel, "config": config.__dict__,
               "half_map_resolution_0.143_angstrom": result.half_fsc.resolution_angstrom(0.143)}
    if truth is not None:
        summary["truth_resolution_0.5_angstrom"] = curves["map vs truth"].resolution_angstrom(0.5)
    with atomic_target(sibling(args.out, ".json")) as tmp:
        Path(tmp).write_text(json.dumps(summary, indent=2) + "\n")
    print(f"wrote {args.out} ({len(particles)} particles): half-map FSC 0.143 at "
          f"{summary['half_map_resolution_0.143_angstrom']:.2f} Å"
          + (f", FSC vs truth 0.5 at {summary['truth_resolution_0.5_angstrom']:.2f} Å"
             if truth is not None else ""))
    return 0
