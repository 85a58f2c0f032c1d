"""Argument groups and loaders shared by several sub-commands."""

from __future__ import annotations

import argparse
from pathlib import Path

from cryoalign.errors import InputError


def number_pair(text: str) -> tuple[float, float]:
    """argparse type of ``MIN,MAX`` (a range; a value starting with ``-`` needs ``--opt=-60,60``)."""
    try:
        lo, hi = (float(x) for x in text.split(","))
    except ValueError as err:
        raise argparse.ArgumentTypeError(f"{text!r}: expected MIN,MAX (two numbers)") from err
    return lo, hi


def number_triple(text: str) -> tuple[float, float, float]:
    """argparse type of ``X,Y,Z`` (a vector)."""
    try:
        x, y, z = (float(v) for v in text.split(","))
    except ValueError as err:
        raise argparse.ArgumentTypeError(f"{text!r}: expected X,Y,Z (three numbers)") from err
    return x, y, z


def add_density_args(parser: argparse.ArgumentParser) -> None:
    """``--map`` or ``--model`` (with ``--box`` and ``--angpix``), and their symmetric forms
    (``--sym`` for a map, ``--assemble`` with ``--radius`` for a model)."""
    g = parser.add_argument_group("density (one of)")
    src = g.add_mutually_exclusive_group(required=True)
    src.add_argument("--map", type=Path, help="3D map (MRC, cubic, even box)")
    src.add_argument("--model", type=Path, help="atomic model (PDB or mmCIF), made into a map")
    g.add_argument("--box", type=int, default=64, help="box size in px for --model (default 64)")
    g.add_argument("--angpix", type=float, default=None,
                   help="pixel size in Å (required for --model; overrides a --map header)")
    g.add_argument("--sym", default=None, metavar="GROUP",
                   help="symmetrise the --map under this point group (RELION's names and axes) "
                        "before simulating (none)")
    g.add_argument("--assemble", default=None, metavar="GROUP",
                   help="simulate the assembly of |G| copies of the --model under this point "
                        "group, the model moved --radius Å along +x first (none)")
    g.add_argument("--radius", type=float, default=0.0, metavar="ANGSTROM",
                   help="distance of the model's centroid from the symmetry axis for --assemble (0)")
    g.add_argument("--turn-domain", default=None, metavar="CHAIN:FIRST-LAST",
                   help="a conformation of the --model: turn this domain (residues FIRST..LAST "
                        "of CHAIN) by --turn-deg about a hinge axis through its centroid "
                        "(cryoalign.density.conformations); the map stays in the model's frame")
    g.add_argument("--turn-deg", type=float, default=0.0, metavar="DEG",
                   help="angle of the --turn-domain turn in degrees (0)")
    g.add_argument("--turn-axis", type=number_triple, default=None, metavar="X,Y,Z",
                   help="direction of the turn axis (model coordinates; default: perpendicular "
                        "to the rest-to-domain line and to the domain's long axis)")
    g.add_argument("--only-domain", default=None, metavar="CHAIN:FIRST-LAST",
                   help="the map of this domain of the --model alone, centred (a smaller "
                        "protein, e.g. junk for a mixture)")


def load_density(args: argparse.Namespace):
    """The map ``(D, D, D)`` float32, its pixel size (Å) and a description of its source."""
    from cryoalign.geometry.symmetry import point_group
    if args.model is not None:
        if args.angpix is None:
            raise InputError("--model needs --angpix (pixel size in Å)")
        if args.sym is not None:
            raise InputError("--sym symmetrises a --map; for a --model use --assemble GROUP --radius R")
        from cryoalign.density.conformations import DomainSelection, conformation_map

        group = point_group(args.assemble) if args.assemble is not None else None
        if args.turn_domain is not None and args.only_domain is not None:
            raise InputError("--turn-domain and --only-domain exclude each other")
        named = args.turn_domain or args.only_domain
        domain = None if named is None else DomainSelection.parse(named)
        if domain is None and (args.turn_deg != 0.0 or args.turn_axis is not None):
            raise InputError("--turn-deg / --turn-axis need --turn-domain CHAIN:FIRST-LAST")
        volume = conformation_map(args.model, args.box, args.angpix, domain, args.turn_deg,
                                  args.turn_axis, alone=args.only_domain is not None,
                                  assembly=None if group is None else group.operators,
                                  assembly_radius_angstrom=args.radius)
        built = "" if group is None else f", assembled {group.name} at radius {args.radius:g} Å"
        if args.turn_domain is not None:
            built += f", domain {domain} turned {args.turn_deg:g}°"
        elif args.only_domain is not None:
            built += f", domain {domain} alone"
        return volume, args.angpix, f"model {args.model} ({args.box} px, {args.angpix} Å/px{built})"
    if args.assemble is not None:
        raise InputError("--assemble builds copies of a --model; for a --map use --sym GROUP")
    if args.turn_domain is not None or args.only_domain is not None:
        raise InputError("--turn-domain / --only-domain select residues of a --model, not of a --map")
    from cryoalign.io.mrc import read_map
    group = point_group(args.sym) if args.sym is not None else None      # before reading
    volume, voxel = read_map(args.map)
    pixel = args.angpix if args.angpix is not None else voxel
    if not pixel > 0:
        raise InputError(f"{args.map}: header voxel size is 0; give the pixel size with --angpix")
    if group is None:
        return volume, pixel, f"map {args.map}"
    from cryoalign.density.symmetrise import symmetrise_map
    return symmetrise_map(volume, group.operators), pixel, f"map {args.map}, symmetrised {group.name}"


def save_figure(fig, path: Path) -> None:
    """Write a matplotlib figure as PNG (150 dpi)."""
    fig.savefig(path, dpi=150)


def sibling(path: Path, suffix: str) -> Path:
    """``map.mrc`` + ``_half1.mrc`` -> ``map_half1.mrc`` (same folder, stem kept)."""
    return path.with_name(path.stem + suffix)


#: Set by the global options of ``cryoalign`` (:func:`configure_output`).
QUIET = False


def configure_output(quiet: bool = False, verbose: bool = False) -> None:
    """``--quiet``: no progress bars; ``--verbose``: the ``cryoalign`` logger's lines (a
    run's ``run.log`` lines among them) to stderr as they are written."""
    import logging
    global QUIET
    QUIET = bool(quiet)
    logger = logging.getLogger("cryoalign")
    for handler in [h for h in logger.handlers if getattr(h, "_cryoalign_cli", False)]:
        logger.removeHandler(handler)
    if verbose:
        handler = logging.StreamHandler()          # stderr, looked up when each line is written
        handler.setFormatter(logging.Formatter("cryoalign: %(message)s"))
        handler._cryoalign_cli = True
        logger.addHandler(handler)
        logger.setLevel(logging.INFO)
    else:
        logger.setLevel(logging.WARNING)


def progress_disabled() -> bool | None:
    """tqdm's ``disable``: ``True`` with ``--quiet``, else ``None`` (hidden when stderr is
    not a terminal)."""
    return True if QUIET else None


class ProgressBars:
    """A ``(label, total) -> update`` factory for the refinement loop: one tqdm bar at a
    time on stderr (hidden when stderr is not a terminal, and with ``--quiet``)."""

    def __init__(self) -> None:
        self._bar = None

    def __call__(self, label: str, total: int):
        from tqdm import tqdm
        self.close()
        self._bar = tqdm(total=total, desc=label, unit="particle", disable=progress_disabled(),
                         leave=False)
        return self._bar.update

    def close(self) -> None:
        if self._bar is not None:
            self._bar.close()
            self._bar = None
