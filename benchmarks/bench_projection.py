"""Projections per second: cryoalign vs ``relion_project`` on the same map, poses and CTFs.

Run from the repository root (RELION 3.1 on PATH):

    python benchmarks/bench_projection.py [--n 2000] [--box 64] [--repeats 3]

Both tools make CTF-modulated, shifted projections of the same map from the same STAR
file. Each run is a separate process (wall time and peak RSS from ``os.wait4``):
``relion_project --ang --ctf`` and ``cryoalign simulate spa --poses`` (end to end,
including start-up and I/O), plus cryoalign's in-process projection kernel alone. The
machine's float32 GEMM rate is measured in the same run; the projector is a gather, not a
GEMM, so its share of that peak is printed only as context. The accuracy lines compare
both projectors with exact line integrals (:func:`line_integral_error`).
"""

from __future__ import annotations

import argparse
import os
import platform
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

from measure import cryoalign_env, gemm_gflops, run_measured  # noqa: E402

from cryoalign.density.atomic import density_from_model  # noqa: E402
from cryoalign.density.blobs import GaussianBlobs  # noqa: E402
from cryoalign.fourier.slicing import project  # noqa: E402
from cryoalign.geometry.rotations import euler_to_matrix  # noqa: E402
from cryoalign.io.mrc import read_images, write_map  # noqa: E402
from cryoalign.io.relion import write_particles  # noqa: E402
from cryoalign.simulate.particles2d import SIMULATION_PAD, SPAConfig, clean_images, random_particle_set  # noqa: E402

KERNEL_SCRIPT = """
import sys, time, numpy as np
sys.path.insert(0, {root!r})
from cryoalign.io.mrc import read_map
from cryoalign.io.relion import read_particles
from cryoalign.simulate.particles2d import clean_images
vol, _ = read_map("map.mrc"); p = read_particles("poses.star")
clean_images(vol, p.take(slice(0, 8)))             # compile the numba kernel first
t = time.perf_counter(); clean_images(vol, p); print(time.perf_counter() - t)
"""


def line_integral_error(box: int, projector: str, pad: int, work: Path, n: int = 200, seed: int = 3
                        ) -> tuple[float, float]:
    """Median and largest relative L2 error against the exact line integrals of 12 Gaussian
    blobs (:class:`~cryoalign.density.blobs.GaussianBlobs`, sigma 2 px, centres within a
    cube of half-width ``box * 14/64``), no CTF, no shift, of ``projector``: "relion"
    (``relion_project --ang``, its default padding), "simulator" (``clean_images`` with
    ``pad``: the compact grid) or "full grid" (:func:`cryoalign.fourier.slicing.project`:
    complex64, the refinement's projector)."""
    rng = np.random.default_rng(seed)
    blobs = GaussianBlobs.random(box, rng)
    volume = blobs.volume(box)
    particles = random_particle_set(SPAConfig(n_particles=n, max_shift_px=0.0), box, 1.0, rng)
    rotations = euler_to_matrix(particles.euler_deg)
    if projector == "relion":
        write_map(work / "blobs.mrc", volume, 1.0)
        write_particles(work / "blob_poses.star", particles.replace(root=str(work)))
        subprocess.run(["relion_project", "--i", "blobs.mrc", "--o", "blobs_relion", "--ang",
                        "blob_poses.star"], cwd=work, capture_output=True, check=True)
        ours = read_images(work / "blobs_relion.mrcs", np.arange(n))
    elif projector == "simulator":
        ours = clean_images(volume.astype(np.float32), particles, apply_ctf=False, pad=pad)
    else:
        ours = project(volume, rotations, pad=pad)
    exact = blobs.projections(rotations, box)
    errors = (np.linalg.norm((ours - exact).reshape(n, -1), axis=1)
              / np.linalg.norm(exact.reshape(n, -1), axis=1))
    return float(np.median(errors)), float(np.max(errors))


def remove(path: Path) -> None:
    """Delete a file or folder if it is there."""
    if path.is_dir():
        shutil.rmtree(path)
    else:
        path.unlink(missing_ok=True)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--n", type=int, default=2000, help="number of projections (2000)")
    ap.add_argument("--box", type=int, default=64, help="box size in px (64)")
    ap.add_argument("--repeats", type=int, default=3, help="runs per tool; best is kept (3)")
    args = ap.parse_args()

    pixel = 3.0 * 64 / args.box
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        volume = density_from_model(ROOT / "synthetic" / "6msm.pdb", args.box, pixel)
        write_map(work / "map.mrc", volume, pixel)
        config = SPAConfig(n_particles=args.n)
        particles = random_particle_set(config, args.box, pixel, np.random.default_rng(0),
                                        stack_name="unused.mrcs")
        write_particles(work / "poses.star", particles.replace(root=str(work)))

        env = cryoalign_env(ROOT)
        cryo = [sys.executable, "-m", "cryoalign.cli.main", "simulate", "spa", "--map",
                "map.mrc", "--poses", "poses.star", "--out", "ours", "--force"]
        relion = ["relion_project", "--i", "map.mrc", "--o", "relion", "--ang",
                  "poses.star", "--ctf"]
        rows: dict[str, list[tuple[float, float]]] = {}
        tools = [("relion_project --ctf (1 thread)", relion, None, ["relion.mrcs", "relion.star"]),
                 ("cryoalign simulate spa --poses", cryo, env, ["ours"])]
        for _ in range(args.repeats):            # interleaved: the machine's speed drifts
            for name, cmd, e, outputs in tools:
                for output in outputs:           # not timed: a rerun would first delete them
                    remove(work / output)
                rows.setdefault(name, []).append(run_measured(cmd, work, e))
        kernel = {}
        for threads in (1, os.cpu_count() or 1):
            e = cryoalign_env(ROOT, threads)
            times = [float(subprocess.run([sys.executable, "-c", KERNEL_SCRIPT.format(root=str(ROOT))],
                                          cwd=work, env=e, capture_output=True, text=True,
                                          check=True).stdout.split()[-1])
                     for _ in range(args.repeats)]
            kernel[threads] = min(times)
        accuracy = {(name, pad): line_integral_error(args.box, name, pad, work)
                    for name, pad in [("relion", 2), ("full grid", 2), ("full grid", 3),
                                      ("simulator", 2), ("simulator", SIMULATION_PAD)]}
    peak = gemm_gflops()

    print(f"# projection benchmark: {args.n} projections, {args.box} px, CTF + shifts; the simulator "
          f"slices a compact (half, bfloat16) grid padded {SIMULATION_PAD}x, trilinear")
    print(f"# machine: {platform.processor() or platform.machine()}, {os.cpu_count()} cores; "
          f"numpy sgemm peak {peak:.1f} GFLOP/s (measured in this run)")
    print(f"{'run':<44}{'wall s':>9}{'proj/s':>11}{'peak RSS MiB':>14}")
    base = None
    for name, runs in rows.items():
        wall, rss = min(r[0] for r in runs), max(r[1] for r in runs)
        rate = args.n / wall
        base = base or rate
        print(f"{name:<44}{wall:>9.2f}{rate:>11.0f}{rss:>14.0f}   (all runs: "
              f"{', '.join(f'{r[0]:.2f}' for r in runs)} s)")
    d = args.box
    samples = args.n * d * (d // 2 + 1)
    for threads, t in kernel.items():
        flop = samples * (8 * 8 + 20)                      # 8 complex taps + coordinates
        print(f"{f'cryoalign kernel only ({threads} thread(s))':<44}{t:>9.2f}{args.n / t:>11.0f}"
              f"{'':>14}  ~{flop / t / 1e9:.2f} GFLOP/s = {100 * flop / t / 1e9 / peak:.1f}% of sgemm peak")
    r_wall, c_wall = (min(r[0] for r in runs) for runs in rows.values())
    for (name, pad), errors in accuracy.items():
        default = " (default)" if name == "simulator" and pad == SIMULATION_PAD else ""
        label = "relion_project" if name == "relion" else f"cryoalign {name}, pad {pad}{default}"
        print(f"error against exact line integrals, {label}: median {100 * errors[0]:.2f}%, "
              f"max {100 * errors[1]:.2f}%")
    print(f"ratio cryoalign/relion (end to end, proj/s): {r_wall / c_wall:.2f}x")
    print(f"ratio cryoalign kernel ({max(kernel)} threads)/relion end to end: "
          f"{r_wall / kernel[max(kernel)]:.2f}x")


if __name__ == "__main__":
    main()
