"""Summarise an MRC file (map, stack or Fourier weight) or a STAR file.

Example usage:
  cryoalign info map.mrc
  cryoalign info particles.star
  cryoalign info --json particles.star

An MRC: shape as (z, y, x) and as the header's nx, ny, nz, data mode, voxel size (x, y,
z, Å), origin, space group (0: image stack, 1: volume), value range, mean and standard
deviation, and header oddities (anisotropic or zero voxel size, non-standard axis order,
header statistics that disagree with the data, NaN/Inf values, a non-zero origin, an
extended header). A STAR file: every data block with its row count and columns; for
particles also the optics groups with their pixel size, box and dimensionality, the
number of particles and image stacks (read as `cryoalign refine` reads them).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path


def add_args(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("file", type=Path, metavar="FILE", help="an MRC (.mrc, .mrcs, .map, .st) "
                        "or STAR (.star) file")
    parser.add_argument("--json", action="store_true", help="print the summary as JSON")


def _rel_close(a: float, b: float, rtol: float = 1e-3) -> bool:
    return abs(a - b) <= rtol * max(abs(a), abs(b), 1e-12)


def mrc_summary(path: Path) -> dict:
    """The header and value statistics of an MRC file, with a list of ``oddities``."""
    import warnings

    import mrcfile
    import numpy as np

    from cryoalign.io.errors import InputError
    if not path.is_file():
        raise InputError(f"{path}: file: expected an existing MRC file (not found)")
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        try:
            mrc = mrcfile.mmap(path, mode="r", permissive=True)
        except (ValueError, OSError, EOFError) as err:
            raise InputError(f"{path}: file: expected a readable MRC file ({err})") from err
    with mrc:
        h = mrc.header
        data = mrc.data
        oddities = [str(w.message) for w in caught]
        vs = mrc.voxel_size
        voxel = [float(vs.x), float(vs.y), float(vs.z)]
        origin = [float(h.origin.x), float(h.origin.y), float(h.origin.z)]
        order = [int(h.mapc), int(h.mapr), int(h.maps)]
        out = {"file": str(path), "kind": "MRC", "shape_zyx": None if data is None else list(data.shape),
               "nx_ny_nz": [int(h.nx), int(h.ny), int(h.nz)], "mode": int(h.mode),
               "dtype": None if data is None else str(data.dtype),
               "voxel_size_angstrom": voxel, "origin_angstrom": origin,
               "space_group": int(h.ispg), "axis_order_mapc_mapr_maps": order,
               "extended_header_bytes": int(h.nsymbt),
               "labels": [bytes(label).decode("ascii", "replace").rstrip("\x00 ")
                          for label in h.label[:int(h.nlabl)]]}
        if int(h.ispg) == 0 and int(h.nz) > 1:
            out["layout"] = f"image stack of {int(h.nz)} images"
        elif int(h.ispg) == 0:
            out["layout"] = "single image"
        else:
            out["layout"] = "volume"
        if data is None:
            oddities.append("no data block")
            out["oddities"] = oddities
            return out
        values = np.asarray(data)
        finite = np.isfinite(values) if np.issubdtype(values.dtype, np.floating) else None
        good = values if finite is None or finite.all() else values[finite]
        if finite is not None and not finite.all():
            oddities.append(f"{int(np.count_nonzero(~finite))} NaN/Inf values")
        if good.size:
            g = good.astype(np.float64)
            out.update(min=float(g.min()), max=float(g.max()), mean=float(g.mean()), std=float(g.std()))
        else:
            out.update(min=None, max=None, mean=None, std=None)
    if not all(v > 0 for v in voxel):
        oddities.append(f"voxel size {voxel} Å: zero or negative (unset header?)")
    elif not (_rel_close(voxel[0], voxel[1]) and _rel_close(voxel[0], voxel[2])):
        if not (out["layout"] != "volume" and _rel_close(voxel[0], voxel[1])):
            oddities.append(f"anisotropic voxel size {voxel} Å")
    if order != [1, 2, 3]:
        oddities.append(f"axis order mapc/mapr/maps {order}, not 1, 2, 3")
    if any(o != 0 for o in origin):
        oddities.append(f"non-zero origin {origin} Å")
    if int(h.nsymbt):
        oddities.append(f"extended header of {int(h.nsymbt)} bytes")
    if good.size:
        stats = {"dmin": ("min", float(h.dmin)), "dmax": ("max", float(h.dmax)),
                 "dmean": ("mean", float(h.dmean)), "rms": ("std", float(h.rms))}
        unset = float(h.dmax) < float(h.dmin) or float(h.rms) < 0
        if unset:
            oddities.append("header statistics unset (dmax < dmin or rms < 0)")
        else:
            spread = max(out["max"] - out["min"], 1e-12)
            wrong = [f"{name} {header:g} (data {out[key]:g})" for name, (key, header) in stats.items()
                     if abs(header - out[key]) > 1e-3 * spread]
            if wrong:
                oddities.append("header statistics differ from the data: " + ", ".join(wrong))
    out["oddities"] = oddities
    return out


def star_summary(path: Path) -> dict:
    """The blocks of a STAR file (rows, columns) and, for particles, the optics groups and
    what :func:`cryoalign.io.relion.read_particles` makes of them."""
    from cryoalign.io.relion import read_particles
    from cryoalign.io.star import read_star
    blocks = read_star(path)
    out = {"file": str(path), "kind": "STAR",
           "blocks": [{"name": f"data_{name}", "rows": int(len(df)), "columns": list(df.columns)}
                      for name, df in blocks.items()]}
    optics = blocks.get("optics")
    if optics is not None:
        groups = []
        for _, row in optics.iterrows():
            g = {k: row[k].item() if hasattr(row[k], "item") else row[k]
                 for k in ("rlnOpticsGroup", "rlnOpticsGroupName", "rlnImagePixelSize",
                           "rlnImageSize", "rlnImageDimensionality", "rlnVoltage",
                           "rlnSphericalAberration", "rlnAmplitudeContrast") if k in row}
            groups.append(g)
        out["optics_groups"] = groups
    if any("rlnImageName" in df.columns for df in blocks.values()):
        try:
            p = read_particles(path)
        except ValueError as err:                  # InputError: say why, keep the blocks
            out["particles_error"] = str(err)
        else:
            stacks = {name.split("@")[-1] for name in p.image_names}
            out["particles"] = {"count": len(p), "pixel_size_angstrom": p.pixel_size_angstrom,
                                "box_size": p.box_size, "dimensionality": p.dimensionality,
                                "image_files": len(stacks),
                                "half_sets": None if p.random_subset is None else
                                sorted(int(s) for s in set(p.random_subset.tolist())),
                                "has_ctf_images": p.ctf_image_names is not None}
    return out


def summary(path: Path) -> dict:
    """:func:`star_summary` for ``.star`` files, else :func:`mrc_summary`."""
    return star_summary(path) if path.suffix.lower() == ".star" else mrc_summary(path)


def _fmt(v) -> str:
    return f"{v:.6g}" if isinstance(v, float) else str(v)


def format_summary(s: dict) -> str:
    """The summary as indented text lines."""
    lines = [f"{s['file']}: {s['kind']}"]
    if s["kind"] == "MRC":
        lines.append(f"  layout: {s['layout']}; shape (z, y, x) {tuple(s['shape_zyx'] or ())}; "
                     f"nx, ny, nz {tuple(s['nx_ny_nz'])}")
        lines.append(f"  mode {s['mode']} ({s['dtype']}); space group {s['space_group']}")
        lines.append("  voxel size (x, y, z): " + ", ".join(_fmt(v) for v in s["voxel_size_angstrom"]) + " Å")
        lines.append("  origin (x, y, z): " + ", ".join(_fmt(v) for v in s["origin_angstrom"]) + " Å")
        if "min" in s:
            lines.append(f"  min {_fmt(s['min'])}, max {_fmt(s['max'])}, mean {_fmt(s['mean'])}, "
                         f"std {_fmt(s['std'])}")
        for label in s["labels"]:
            lines.append(f"  label: {label}")
        lines += [f"  oddity: {o}" for o in s["oddities"]] or ["  no header oddities"]
        return "\n".join(lines)
    for b in s["blocks"]:
        lines.append(f"  {b['name']}: {b['rows']} rows, {len(b['columns'])} columns: "
                     + " ".join(b["columns"]))
    for g in s.get("optics_groups", []):
        lines.append("  optics group " + ", ".join(f"{k} {_fmt(v)}" for k, v in g.items()))
    if "particles" in s:
        p = s["particles"]
        lines.append(f"  particles: {p['count']}, {p['dimensionality']}D, box {p['box_size']} px, "
                     f"{_fmt(p['pixel_size_angstrom'])} Å/px, {p['image_files']} image file(s)"
                     + ("" if p["half_sets"] is None else f", half sets {p['half_sets']}")
                     + (", rlnCtfImage volumes" if p["has_ctf_images"] else ""))
    if "particles_error" in s:
        lines.append(f"  not readable as particles: {s['particles_error']}")
    return "\n".join(lines)


def main(args: argparse.Namespace) -> int:
    s = summary(args.file)
    print(json.dumps(s, indent=1) if args.json else format_summary(s))
    return 0
