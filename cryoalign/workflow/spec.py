"""A sweep workflow read from TOML: fixed options and the values to sweep.

Example (``workflows/spa_snr_count.toml``)::

    name = "spa_snr_count"
    kind = "spa"                    # "spa" (simulate spa -> refine) or "subtomo" (-> sta)
    box = 64                        # the shipped phantom, Fourier-cropped to this box (px)
    start_lowpass_angstrom = 40     # the starting reference: the truth low-passed here

    [simulate]                      # `cryoalign simulate spa` options, without the dashes
    n = 1000
    max-shift-px = 3
    seed = 42

    [refine]                        # `cryoalign refine` (or `sta`) options
    max-iter = 8

    [sweep]                         # "section.option" = [values]: every combination runs
    "simulate.snr" = [0.02, 0.05, 0.1]
    "simulate.n" = [1000, 5000]

Each value becomes ``--option=value`` on that command's line; a list value repeats the
option (``"simulate.tilt-range" = [["-60,60", "-45,65"], ["-40,40"]]`` sweeps two wedge
sets). ``map = "path.mrc"`` replaces the shipped phantom. Option names are checked by the
commands' own parsers before any case runs.
"""

from __future__ import annotations

import itertools
import re
from dataclasses import dataclass, field
from pathlib import Path

from cryoalign.io.errors import InputError

try:
    import tomllib
except ModuleNotFoundError:                      # Python 3.10
    import tomli as tomllib

SECTIONS = ("simulate", "refine")


@dataclass(frozen=True)
class Case:
    """One combination of the sweep: its id (a folder name) and the swept values."""

    case_id: str
    values: dict


@dataclass(frozen=True)
class Workflow:
    """A parsed workflow file (see the module docstring)."""

    name: str
    kind: str
    box: int
    start_lowpass_angstrom: float
    map_path: str | None
    options: dict = field(default_factory=dict)    # {"simulate": {...}, "refine": {...}}
    sweep: dict = field(default_factory=dict)      # {"simulate.snr": [...], ...}
    source: str = ""

    @property
    def refine_command(self) -> str:
        return "refine" if self.kind == "spa" else "sta"

    def cases(self) -> list[Case]:
        """Every combination of the swept values, in file order."""
        keys = list(self.sweep)
        out = []
        for combo in itertools.product(*(self.sweep[k] for k in keys)):
            values = dict(zip(keys, combo))
            out.append(Case(_case_id(values), values))
        return out

    def arguments(self, case: Case, section: str) -> list[str]:
        """``--option=value`` arguments of one command for a case (fixed, then swept)."""
        merged = dict(self.options.get(section, {}))
        for key, value in case.values.items():
            sec, opt = key.split(".", 1)
            if sec == section:
                merged[opt] = value
        args = []
        for opt, value in merged.items():
            for v in value if isinstance(value, list) else [value]:
                args.append(f"--{opt}" if v is True else f"--{opt}={v}")
        return args


def _case_id(values: dict) -> str:
    """A readable, filesystem-safe folder name: ``snr0.05_n1000``."""
    parts = []
    for key, value in values.items():
        text = ",".join(map(str, value)) if isinstance(value, list) else str(value)
        parts.append(key.split(".", 1)[1].replace("-", "") + re.sub(r"[^0-9A-Za-z.,+-]", "", text))
    return "_".join(parts).replace(",", "x") or "single"


def read_workflow(path: str | Path) -> Workflow:
    """Parse and check a workflow file; :class:`InputError` names the file and the key."""
    path = Path(path)
    if not path.is_file():
        raise InputError.at(path, "file", "an existing workflow TOML file", where="not found")
    try:
        data = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as e:
        raise InputError.at(path, "file", "valid TOML", where=str(e)) from None
    kind = data.get("kind", "spa")
    if kind not in ("spa", "subtomo"):
        raise InputError.at(path, "kind", "'spa' or 'subtomo'", got=kind)
    sweep = data.get("sweep", {})
    for key, values in sweep.items():
        if key.split(".", 1)[0] not in SECTIONS or "." not in key:
            raise InputError.at(path, f"sweep.{key}", "a 'simulate.OPTION' or 'refine.OPTION' key")
        if not isinstance(values, list) or not values:
            raise InputError.at(path, f"sweep.{key}", "a non-empty list of values", got=values)
    unknown = set(data) - {"name", "kind", "box", "start_lowpass_angstrom", "map", "sweep", *SECTIONS}
    if unknown:
        raise InputError.at(path, sorted(unknown)[0], "one of name, kind, box, "
                            "start_lowpass_angstrom, map, simulate, refine, sweep")
    box = data.get("box", 64)
    if not isinstance(box, int) or box < 16 or box % 2:
        raise InputError.at(path, "box", "an even number of pixels >= 16", got=box)
    return Workflow(name=str(data.get("name", path.stem)), kind=kind, box=box,
                    start_lowpass_angstrom=float(data.get("start_lowpass_angstrom", 40.0)),
                    map_path=data.get("map"),
                    options={s: dict(data.get(s, {})) for s in SECTIONS}, sweep=dict(sweep),
                    source=str(path))
