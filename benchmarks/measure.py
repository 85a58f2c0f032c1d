"""Shared measuring helpers for the benchmark scripts: child-process wall time and peak
RSS, and the machine's float32 GEMM rate measured in the same run."""

from __future__ import annotations

import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np


def run_measured(cmd: list[str], cwd: Path, env: dict | None = None,
                 timeout: float | None = None) -> tuple[float, float]:
    """Run ``cmd``; return (wall seconds, peak RSS in MiB) of that child process. Its CPU
    seconds (user + system, children included) are kept in ``LAST_CPU_SECONDS``. Past
    ``timeout`` seconds the process group is killed and TimeoutError raised."""
    t0 = time.perf_counter()
    errors = tempfile.TemporaryFile()       # a file, not a pipe: a chatty child never blocks
    proc = subprocess.Popen(cmd, cwd=cwd, env=env, stdout=subprocess.DEVNULL,
                            stderr=errors, start_new_session=True)
    while True:
        pid, status, usage = os.wait4(proc.pid, 0 if timeout is None else os.WNOHANG)
        if pid:
            break
        if time.perf_counter() - t0 > timeout:
            os.killpg(proc.pid, 9)
            os.wait4(proc.pid, 0)
            LAST_CPU_SECONDS[0] = float("nan")       # the killed ranks were never waited for
            raise TimeoutError(f"{cmd[0]} stopped after {timeout:.0f} s")
        time.sleep(1.0)
    wall = time.perf_counter() - t0
    LAST_CPU_SECONDS[0] = usage.ru_utime + usage.ru_stime
    if os.waitstatus_to_exitcode(status) != 0:
        errors.seek(0)
        raise RuntimeError(f"{' '.join(cmd)} failed: {errors.read().decode(errors='replace')[-2000:]}")
    return wall, usage.ru_maxrss / 1024.0


LAST_CPU_SECONDS = [0.0]


def gemm_gflops(n: int = 1024, k: int = 2048, m: int = 2048, repeats: int = 5,
                complex_valued: bool = False) -> float:
    """Best-of-``repeats`` GEMM rate of numpy's BLAS on this machine, GFLOP/s: float32
    (sgemm), or complex64 (cgemm, 8 real FLOP per multiply-add) with ``complex_valued``."""
    a = np.random.default_rng(0).standard_normal((n, k), dtype=np.float32)
    b = np.random.default_rng(1).standard_normal((k, m), dtype=np.float32)
    if complex_valued:
        a, b = a + 1j * a[:, ::-1], b + 1j * b[::-1]
        a, b = a.astype(np.complex64), b.astype(np.complex64)
    best = best_seconds(lambda: a @ b, repeats)
    return (8.0 if complex_valued else 2.0) * n * k * m / best / 1e9


def best_seconds(fn, repeats: int = 3) -> float:
    """The best of ``repeats`` timed calls of ``fn`` (after one untimed call)."""
    fn()
    best = np.inf
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t)
    return best


def cryoalign_env(root: Path, threads: int | None = None) -> dict:
    """The environment for running the package from ``root`` in a child process."""
    env = dict(os.environ, PYTHONPATH=str(root))
    if threads is not None:
        env["NUMBA_NUM_THREADS"] = str(threads)
    return env


def blob_structure(box_size: int = 64, n_blobs: int = 40, seed: int = 7, sigma_px: float = 2.5) -> np.ndarray:
    """A second structure, unlike CFTR: ``n_blobs`` Gaussian blobs (``sigma_px``) of random
    weights at random points of an ellipsoid with semi-axes 0.40, 0.28 and 0.22 D about
    the box centre, in a ``(D, D, D)`` map (asymmetric; independent of the package)."""
    from scipy.ndimage import gaussian_filter
    rng = np.random.default_rng(seed)
    axes = np.array([0.40, 0.28, 0.22]) * box_size
    volume = np.zeros((box_size,) * 3)
    placed = 0
    while placed < n_blobs:
        p = rng.uniform(-1, 1, 3)
        if np.sum(p ** 2) < 1:
            volume[tuple(np.round(p * axes).astype(int) + box_size // 2)] += rng.uniform(0.5, 1.0)
            placed += 1
    return gaussian_filter(volume, sigma_px).astype(np.float32)


#: Where :func:`symmetric_blob_structure` puts its monomer: (centre (x, y, z), radius), in
#: units of the box. D2's is farther from all three two-fold axes than C4's from its one,
#: so that its four copies stay apart (at C4's place they fused into one blob whose poses
#: no refinement, C1 or D2, found better than 11° median).
MONOMER_PLACES = {"C4": ((0.17, 0.07, 0.05), 0.12), "D2": ((0.20, 0.14, 0.12), 0.09)}


def symmetric_blob_structure(group: str, box_size: int = 64, n_blobs: int = 24, seed: int = 5,
                             sigma_px: float = 2.0) -> np.ndarray:
    """A symmetric structure: an asymmetric monomer of ``n_blobs`` Gaussian blobs
    (``sigma_px``) within a ball off the symmetry axes (:data:`MONOMER_PLACES`), copied by
    each operator of ``group`` (``"C4"`` or ``"D2"``, whose operators keep integer points on
    the grid), in a ``(D, D, D)`` map."""
    from scipy.ndimage import gaussian_filter

    from cryoalign.geometry.symmetry import point_group
    if group not in MONOMER_PLACES:
        raise ValueError(f"group {group!r}: expected C4 or D2 (operators that keep the grid)")
    operators = np.rint(point_group(group).operators).astype(int)
    place, radius = MONOMER_PLACES[group]
    rng = np.random.default_rng(seed)
    centre, c = np.array(place) * box_size, box_size // 2
    volume = np.zeros((box_size,) * 3)
    placed = 0
    while placed < n_blobs:
        p = rng.uniform(-1, 1, 3)
        if np.sum(p ** 2) < 1:
            xyz, weight = np.rint(centre + radius * box_size * p).astype(int), rng.uniform(0.5, 1.0)
            for op in operators:
                x, y, z = op @ xyz + c
                volume[z, y, x] += weight
            placed += 1
    return gaussian_filter(volume, sigma_px).astype(np.float32)


def spa_workspace(work: Path | None, prefix: str, root: Path,
                  structure: str = "cftr") -> tuple[Path, list[str], dict]:
    """The benchmarks' single-particle work folder (``work``, or a new temporary one) with
    the structure as ``truth.mrc`` (``"cftr"``: the shipped CFTR map, 64 px, 3 Å/px;
    ``"blobs"``: :func:`blob_structure` at the same box and pixel; ``"c4"``, ``"d2"``:
    :func:`symmetric_blob_structure`) and it low-passed to
    40 Å as ``start40.mrc``; returns (folder, the ``cryoalign`` command line, the child
    environment)."""
    from cryoalign.density.phantom import load_phantom
    from cryoalign.fourier.filters import lowpass
    from cryoalign.io.mrc import write_map
    work = work or Path(tempfile.mkdtemp(prefix=prefix))
    work.mkdir(parents=True, exist_ok=True)
    volume, pixel = load_phantom()
    if structure == "blobs":
        volume = blob_structure(volume.shape[0])
    elif structure in ("c4", "d2"):
        volume = symmetric_blob_structure(structure.upper(), volume.shape[0])
    elif structure != "cftr":
        raise ValueError(f"structure {structure!r}: expected 'cftr', 'blobs', 'c4' or 'd2'")
    write_map(work / "truth.mrc", volume, pixel)
    write_map(work / "start40.mrc", lowpass(volume, 40.0, pixel), pixel)
    return work, [sys.executable, "-m", "cryoalign.cli.main"], cryoalign_env(root)


def picked_star(folder: Path) -> Path:
    """``folder/picked.star``, the simulated particles without angles or origins (what a
    refinement is given: it takes a STAR's origins as its first centres), written from the
    folder's ``particles.star`` if a simulation made before it existed lacks it."""
    from cryoalign.io.relion import read_particles, write_particles
    from cryoalign.runs.datasets import PICKED_STAR, as_picked
    target = Path(folder) / PICKED_STAR
    if not target.exists():
        write_particles(target, as_picked(read_particles(Path(folder) / "particles.star")))
    return target


def simulate_spa(work: Path, folder: str, n: int, snr: float, cli: list[str], env: dict,
                 seed: int = 42, map_name: str = "truth.mrc", max_shift_px: float = 3.0) -> None:
    """Simulate the refinement benchmark's particles of ``work/map_name`` into
    ``work/folder`` unless there (CTF 1-3 µm, origins up to ``max_shift_px``)."""
    if not (work / folder / "particles.star").exists():
        run_measured(cli + ["simulate", "spa", "--map", map_name, "--out", folder, "--n", str(n),
                            "--snr", str(snr), "--max-shift-px", f"{max_shift_px:g}", "--defocus-range",
                            "10000,30000", "--seed", str(seed)], work, env)
