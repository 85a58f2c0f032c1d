"""STAR files: thin wrappers on :mod:`starfile` that always use ``dict[str, DataFrame]``."""

from __future__ import annotations

import os
from typing import Iterable

import pandas as pd
import starfile
from starfile.writer import StarWriter

from .errors import InputError
from .mrc import atomic_target

PathLike = str | os.PathLike

#: Columns that are always text, even when a value looks like a number.
STRING_COLUMNS = ("rlnImageName", "rlnCtfImage", "rlnMicrographName", "rlnOpticsGroupName",
                  "rlnReferenceImage", "rlnMtfFileName", "rlnMicrographMovieName",
                  "rlnTomoName", "rlnOriginalImageName")

VERSION_LINE = "# version 30001"


def read_star(path: PathLike, parse_as_string: Iterable[str] = STRING_COLUMNS
              ) -> dict[str, pd.DataFrame]:
    """Read every data block of a STAR file as ``{block name: DataFrame}``.

    Block names lose their ``data_`` prefix (``data_`` alone gives ``""``); columns lose
    their leading underscore. A simple (non-loop) block becomes a one-row DataFrame.
    Raises :class:`InputError` for a missing file or one with no parseable data block.
    """
    if not os.path.isfile(path):
        raise InputError.at(path, "file", "an existing STAR file", where="not found")
    try:
        blocks = starfile.read(path, always_dict=True, parse_as_string=list(parse_as_string))
    except Exception as e:  # starfile/pandas raise many types for malformed text
        raise InputError.at(path, "file", "a parseable STAR file", where=str(e)) from e
    if not blocks:
        raise InputError.at(path, "file", "a STAR file with at least one data_ block",
                            where="none found")
    out: dict[str, pd.DataFrame] = {}
    for name, block in blocks.items():
        if isinstance(block, dict):
            block = pd.DataFrame({k: [v] for k, v in block.items()})
        elif not isinstance(block, pd.DataFrame):
            raise InputError.at(path, f"data_{name}", "a loop or simple block")
        out[name] = block
    return out


def star_text(blocks: dict[str, pd.DataFrame], float_format: str = "%.12g") -> str:
    """RELION 3.1 style text: ``# version 30001`` then ``data_<name>`` before each block."""
    parts = []
    for name, df in blocks.items():
        if not isinstance(df, pd.DataFrame):
            raise TypeError(f"block {name!r}: expected a pandas DataFrame, got {type(df)}")
        text = StarWriter({name: df}, float_format=float_format).to_string()
        body = text.split("\n", 1)[1].lstrip("\n")  # drop starfile's "# Created by" line
        parts.append(f"{VERSION_LINE}\n\n{body}")
    return "\n".join(parts)


def write_star(path: PathLike, blocks: dict[str, pd.DataFrame],
               float_format: str = "%.12g") -> None:
    """Atomically write ``{block name: DataFrame}`` as a RELION 3.1 STAR file.

    Each block is preceded by the ``# version 30001`` line RELION 3.1 writes (the file
    starts with it). Floats use ``float_format`` (default: 12 significant digits).
    """
    text = star_text(blocks, float_format)
    with atomic_target(path) as tmp:
        with open(tmp, "w") as f:
            f.write(text)
