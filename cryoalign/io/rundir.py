"""Run folders: identity, per-iteration checkpoints written atomically, and resuming.

Layout of ``DIR``::

    run.json                 inputs (paths, sizes, SHA-256), options, seed, version, command
    iterations/it_NNN/       one finished iteration: state.npz, half1.mrc, half2.mrc, map.mrc,
                             mask.mrc (the references' mask), half1_unfil.mrc, half2_unfil.mrc
                             (unfiltered, unmasked), particles.star, fsc.csv
                             (written in a temporary folder, then
                             renamed into place: a folder here is always complete)
    latest                   the number of the last finished iteration (replaced atomically)
    metrics.json             per-iteration history (rewritten after every iteration)
    map.mrc half1.mrc half2.mrc mask.mrc half*_unfil.mrc particles.star fsc.csv
                             copies of the latest iteration
    *.png, run.log           plots and the log

An interrupted run loses at most the iteration in flight; ``--continue`` removes what it
left half-written (temporary ``.it_NNN.*`` folders and ``.*.tmp`` files), restarts from
``latest`` and refuses a folder whose ``run.json`` names other inputs or options.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import shutil
import tempfile
from pathlib import Path

import numpy as np

from cryoalign.io.errors import InputError
from cryoalign.io.mrc import atomic_target


def file_identity(path: str | os.PathLike) -> dict:
    """Path, size and SHA-256 of an input file."""
    p = Path(path)
    digest = hashlib.sha256()
    with open(p, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    return {"path": str(p.resolve()), "bytes": p.stat().st_size, "sha256": digest.hexdigest()}


def write_json(path: Path, payload: dict) -> None:
    """Write JSON atomically."""
    with atomic_target(path) as tmp:
        Path(tmp).write_text(json.dumps(payload, indent=2, default=_jsonable) + "\n")


RESUMABLE_OPTIONS = ("max_iter", "threads", "chunk_size")


def _comparable(section):
    """A run's inputs or options without those a resumed run may change."""
    if not isinstance(section, dict):
        return section
    return {k: v for k, v in section.items() if k not in RESUMABLE_OPTIONS}


def _jsonable(x):
    if isinstance(x, (np.floating, np.integer)):
        return x.item()
    if isinstance(x, np.ndarray):
        return x.tolist()
    return str(x)


class RunDirectory:
    """A refinement's output folder (see the module docstring)."""

    def __init__(self, path: str | os.PathLike):
        self.path = Path(path)

    @property
    def iterations(self) -> Path:
        return self.path / "iterations"

    def start(self, identity: dict, resume: bool) -> int:
        """Claim the folder for the run ``identity``; return the iteration to resume after
        (0 for a new run). A new run refuses a folder that already holds a run; a resumed
        one refuses a folder whose run differs in its inputs or options."""
        run_json = self.path / "run.json"
        if run_json.exists():
            previous = json.loads(run_json.read_text())
            if not resume:
                raise InputError(f"{self.path}: already holds a run (run.json); use --continue "
                                 "to resume it or choose another --out")
            for key in ("inputs", "config"):
                old, new = (_comparable(previous.get(key)),
                            _comparable(json.loads(json.dumps(identity.get(key), default=_jsonable))))
                if old != new:
                    raise InputError(f"{run_json}: field {key}: the folder holds a different run "
                                     f"than the one asked to continue")
            self._remove_leftovers()
            return self.latest()
        if resume:
            raise InputError(f"{self.path}: no run to continue (run.json missing)")
        if self.path.exists() and any(self.path.iterdir()):
            raise InputError(f"{self.path}: expected an empty or new folder for a new run")
        self.iterations.mkdir(parents=True, exist_ok=True)
        write_json(run_json, identity)
        return 0

    def _remove_leftovers(self) -> None:
        """Remove what a killed run left half-written: temporary iteration folders
        (``iterations/.it_NNN.*``) and temporary files (``.NAME.*.tmp``); finished
        iterations, ``latest`` and the other files are never temporary."""
        if self.iterations.is_dir():
            for tmp in self.iterations.glob(".it_*"):
                shutil.rmtree(tmp, ignore_errors=True)
        for folder in (self.path, self.iterations):
            for tmp in folder.glob(".*.tmp") if folder.is_dir() else ():
                with contextlib.suppress(OSError):
                    tmp.unlink()

    def latest(self) -> int:
        """The last finished iteration (0 if none)."""
        f = self.path / "latest"
        return int(f.read_text().strip()) if f.exists() else 0

    def iteration_dir(self, iteration: int) -> Path:
        return self.iterations / f"it_{iteration:03d}"

    def commit_iteration(self, iteration: int, write_files,
                         keep_in_iteration: tuple[str, ...] = ("state.npz",)) -> Path:
        """Write an iteration's files with ``write_files(folder)`` into a temporary folder,
        rename it into place, copy its files to the top level (except
        ``keep_in_iteration``: files the caller writes there itself, or not at all), then
        update ``latest``."""
        final = self.iteration_dir(iteration)
        tmp = Path(tempfile.mkdtemp(dir=self.iterations, prefix=f".it_{iteration:03d}."))
        try:
            write_files(tmp)
            if final.exists():                      # left by a run killed after the rename
                shutil.rmtree(final)
            os.replace(tmp, final)
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)
            raise
        for f in final.iterdir():
            if f.name not in keep_in_iteration:
                with atomic_target(self.path / f.name) as t:
                    shutil.copyfile(f, t)
        with atomic_target(self.path / "latest") as t:
            Path(t).write_text(f"{iteration}\n")
        return final

    def log(self, line: str) -> None:
        """Append a line to ``run.log``."""
        with open(self.path / "run.log", "a") as f:
            f.write(line.rstrip("\n") + "\n")


def write_metrics(path: Path, seed: int, config: dict, history) -> None:
    """Write ``metrics.json`` (atomically): the seed, the options and the per-iteration
    history (:class:`~cryoalign.refinement.state.IterationRecord` s)."""
    from cryoalign.refinement.state import history_to_json
    write_json(path, {"seed": seed, "config": config, "iterations": history_to_json(tuple(history))})


def read_metrics(path: Path) -> tuple[dict, tuple]:
    """Read ``metrics.json``: (its seed and options, the history as
    :class:`~cryoalign.refinement.state.IterationRecord` s)."""
    from cryoalign.refinement.state import history_from_json
    try:
        metrics = json.loads(Path(path).read_text())
    except (OSError, ValueError) as err:
        raise InputError(f"{path}: not a readable metrics.json ({err})") from err
    return ({k: v for k, v in metrics.items() if k != "iterations"},
            history_from_json(metrics.get("iterations", []), str(path)))


def save_state(path: Path, state) -> None:
    """Write a state (anything with ``to_arrays()``: a
    :class:`~cryoalign.refinement.state.RefineState`, an ab initio state) as ``.npz``
    (atomically)."""
    with atomic_target(path) as tmp:
        with open(tmp, "wb") as f:
            np.savez(f, **state.to_arrays())


def load_state(path: Path, kind=None):
    """Read a state written by :func:`save_state`: a
    :class:`~cryoalign.refinement.state.RefineState`, or of the class ``kind`` (one with
    ``from_arrays(arrays, source)``, e.g. an ab initio state)."""
    from cryoalign.refinement.state import RefineState
    kind = RefineState if kind is None else kind
    try:
        with np.load(path) as z:
            return kind.from_arrays(z, str(path))
    except (OSError, KeyError, ValueError) as err:
        raise InputError(f"{path}: not a readable refinement checkpoint ({err})") from err
