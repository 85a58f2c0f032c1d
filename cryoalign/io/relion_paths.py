"""Where the images a RELION STAR file names are, and how a STAR file written now names them.

Image names are found as RELION and cryoalign write them (:func:`locate`): against the STAR
file's folder (``ParticleSet.root``), else the working directory (RELION's project folder),
else each folder above the STAR file's. Written names are relative to the working directory
(the project folder RELION runs in) when the file and the STAR file are inside it, absolute
otherwise (:func:`written_name`).
"""

from __future__ import annotations

import os
from collections.abc import Sequence

from ..types import ParticleSet

PathLike = str | os.PathLike


def split_image_name(name: str) -> tuple[int | None, str]:
    """``'000007@stack.mrcs'`` -> ``(7, 'stack.mrcs')``; a plain path -> ``(None, path)``.

    A RELION ``:mrc``/``:mrcs`` type suffix is kept in the path part. Raises ``ValueError``
    if the number is not an integer >= 1 or the path is empty.
    """
    if "@" in name:
        head, path = name.split("@", 1)
        if not head.strip().isdigit() or int(head) < 1 or not path:
            raise ValueError(name)
        return int(head), path
    if not name:
        raise ValueError(name)
    return None, name


def file_part(path: str) -> str:
    """Strip RELION's ``:mrc``/``:mrcs`` file type suffix."""
    for suffix in (":mrcs", ":mrc"):
        if path.endswith(suffix):
            return path[: -len(suffix)]
    return path


def path_part(name: str) -> str:
    """The path part of an image name (the whole name if it does not parse)."""
    try:
        return split_image_name(name)[1]
    except ValueError:
        return name


def names_root(star_dir: str, name: str) -> str:
    """The absolute folder a STAR file's names are relative to: the folder (of those
    :func:`locate` tries, in its order) where ``name`` exists; ``star_dir`` if none.
    Fixed when the file is read, so a dask worker in another working directory finds the
    same files."""
    found = locate(star_dir, name)
    rel = file_part(name)
    if os.path.isabs(rel) or not found.endswith(os.sep + os.path.normpath(rel)):
        return os.path.abspath(star_dir)
    return found[: -len(os.path.normpath(rel))].rstrip(os.sep) or os.sep


def locate(root: str, name: str) -> str:
    """The absolute file a STAR file's ``name`` (no ``N@`` part) denotes.

    Tried in order: the STAR file's folder ``root`` (cryoalign's own layout); the working
    directory (RELION's: names relative to the project folder its jobs run in, as in
    ``Refine3D/job010/run_data.star`` naming ``Extract/job005/a.mrcs``); each folder above
    ``root`` (the same project read from elsewhere). The first that exists wins; if none
    does, the reading against ``root``, for the error message."""
    rel = file_part(name)
    here = os.path.normpath(os.path.join(os.path.abspath(root), rel))
    if os.path.isabs(rel) or os.path.exists(here):
        return here
    tried = [os.path.abspath(rel)]
    parent = os.path.dirname(os.path.abspath(root))
    while True:
        tried.append(os.path.normpath(os.path.join(parent, rel)))
        if os.path.dirname(parent) == parent:
            break
        parent = os.path.dirname(parent)
    return next((f for f in tried if os.path.exists(f)), here)


def written_name(name: str, root: str, star_path: str, project: str | None = None) -> str:
    """``name`` (read against ``root``) as the STAR file ``star_path`` written now names it:
    relative to ``project`` (default: the working directory, where RELION runs) when both
    the file and ``star_path`` are inside it, absolute otherwise (a STAR file outside the
    project is then read from anywhere); the ``N@`` part and a ``:mrcs`` suffix are kept."""
    index, rel = split_image_name(name)
    suffix = rel[len(file_part(rel)):]
    full = locate(root, rel)
    base = os.path.abspath(os.getcwd() if project is None else project)
    inside = all(os.path.commonpath([f, base]) == base
                 for f in (full, os.path.abspath(star_path)))
    new = (os.path.relpath(full, base) if inside else full).replace(os.sep, "/") + suffix
    return new if index is None else f"{name.split('@', 1)[0]}@{new}"


def written_names(names: Sequence[str], root: str, star_path: str,
                  project: PathLike | None = None) -> list[str]:
    """:func:`written_name` of each of ``names``, each file located once (a stack's
    particles share one file)."""
    files: dict[str, str] = {}
    out = []
    base = None if project is None else os.fspath(project)
    for name in names:
        index, rel = split_image_name(name)
        if rel not in files:
            files[rel] = written_name(rel, root, star_path, base)
        out.append(files[rel] if index is None else f"{name.split('@', 1)[0]}@{files[rel]}")
    return out


def resolve_image_path(particles: ParticleSet, i: int) -> tuple[str, int | None]:
    """``(absolute file, zero-based image index)`` of particle ``i``; index None for a
    whole-file particle (a 3D subtomogram or a single-image file). The file is found as
    :func:`locate` says."""
    index, rel = split_image_name(particles.image_names[i])
    return locate(particles.root, rel), None if index is None else index - 1
