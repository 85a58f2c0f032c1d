"""Symmetry expansion: one row per symmetry mate of each particle (as
``relion_particle_symmetry_expand``).

Example usage:
  cryoalign expand --particles run/particles.star --sym C4 --out expanded.star

Each particle becomes |G| rows with the poses ``A @ S`` for every operator ``S`` of the
group (the identity first, so the first row of each is the particle as it was), all
other columns copied: the input of focused work (classification or refinement of one
subunit). Image names stay relative to the project folder, as in the input.
"""

from __future__ import annotations

import argparse
from pathlib import Path


def add_args(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--particles", type=Path, required=True, help="RELION particles STAR")
    parser.add_argument("--sym", required=True, metavar="GROUP",
                        help="point group, RELION's names and axes (Cn, Dn, T, O, I, I1-I4)")
    parser.add_argument("--out", type=Path, required=True, help="the expanded particles STAR")


def main(args: argparse.Namespace) -> int:
    from cryoalign.geometry.symmetry import expand_particles, point_group
    from cryoalign.io.relion import read_particles, write_particles

    group = point_group(args.sym)                  # a bad name fails before any reading
    particles = read_particles(args.particles)
    expanded = expand_particles(particles, group)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    write_particles(args.out, expanded)
    print(f"wrote {args.out}: {len(particles)} particles x {group.order} {group.name} mates = "
          f"{len(expanded)} rows")
    return 0
