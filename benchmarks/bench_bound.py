"""The bounds of a refinement's accuracy on a simulated stack, with refine's own search.

Run from the repository root:

    python benchmarks/bench_bound.py --particles sim/particles.star --truth-map sim/truth.mrc
                                     [--run RUN] [--diameter 160] [--work DIR]

Both bounds search every particle with the scoring, grids and noise model of ``cryoalign
refine``: one iteration with the global search (HEALPix, top-k, then the local passes down
to the finest step), then the final iteration (posterior-mean poses, pose sigmas), each
against fixed references. The noise model is the particles' residuals against the true
map at the true poses (the best one a run could estimate).

- **perfect reference**: both halves searched against the true map (masked as refine
  masks its references);
- **half oracle**: each half's particles searched against the *other* half's true-pose
  reconstruction, filtered shell by shell by its least-squares fit to the truth (the
  FSC-weighted filter ``FSC |V| / |X|``): the best reference a gold-standard run could have.

The search radius is that of the half-oracle maps' gold-standard resolution (FSC 0.143).
It prints each bound's median / p90 error and fraction within 5°, and with ``--run`` that
run's figures and its gap to both (the ratio of medians and of p90s).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from cryoalign.fourier.frequencies import shell_index  # noqa: E402
from cryoalign.fourier.transforms import irfft_centered, rfft_centered  # noqa: E402
from cryoalign.geometry.rotations import euler_to_matrix, matrix_to_euler  # noqa: E402
from cryoalign.io.mrc import read_map  # noqa: E402
from cryoalign.io.relion import load_particle_images, read_particles  # noqa: E402
from cryoalign.reconstruct.pipeline import ReconstructConfig, reconstruct_particles  # noqa: E402
from cryoalign.refinement.config import RefineConfig  # noqa: E402
from cryoalign.refinement.iteration import initial_state, iterate, particle_mask  # noqa: E402
from cryoalign.refinement.noise_model import residual_noise  # noqa: E402
from cryoalign.refinement.origins import input_origins_px  # noqa: E402
from cryoalign.runs.inputs import particle_data  # noqa: E402
from cryoalign.types import ParticleSet  # noqa: E402
from cryoalign.validate.calibration import error_calibration  # noqa: E402
from cryoalign.validate.poses import evaluate_poses  # noqa: E402


def fitted_to_truth(volume: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """``volume`` filtered by its per-shell least-squares scale onto ``truth``
    (``Re sum X* V / sum |X|^2`` = FSC ``|V| / |X|``): the truth-informed Wiener filter."""
    x, v = rfft_centered(volume, 3), rfft_centered(truth, 3)
    shells = shell_index(volume.shape).ravel()
    cross = np.bincount(shells, np.real(np.conj(x) * v).ravel())
    power = np.bincount(shells, (np.abs(x) ** 2).ravel())
    scale = np.divide(cross, power, out=np.zeros_like(cross), where=power > 0)
    return irfft_centered(x * scale[shells].reshape(x.shape), volume.shape).astype(np.float32)


def bound(name: str, references: np.ndarray, resolution: float, particles: ParticleSet, truth: ParticleSet,
          config: RefineConfig) -> dict:
    """Search the particles against fixed half ``references`` ``(2, D, D, D)`` (one global
    iteration, then the final one) and evaluate against the truth."""
    t0 = time.perf_counter()
    data = particle_data(particles, config)
    true_rotations = euler_to_matrix(truth.euler_deg)
    true_origins = input_origins_px(truth, 2)
    start = initial_state(data, references[0], config)
    noise = residual_noise(data, start.subsets, references, true_rotations, true_origins, config)
    state = replace(start, references=references.astype(np.float32), resolution_angstrom=resolution,
                    inv_sigma2=noise, frame_reference=np.zeros(0, np.float32))
    found, _ = iterate(state, data, config, global_now=True)
    state = replace(found, references=state.references, resolution_angstrom=resolution, inv_sigma2=noise)
    final, _ = iterate(state, data, config, global_now=False, final=True)
    posed = particles.replace(euler_deg=matrix_to_euler(final.rotations),
                              origins_angstrom=final.origins_px * particles.pixel_size_angstrom)
    evaluation = evaluate_poses(posed, truth)
    row = {"bound": name, "seconds": time.perf_counter() - t0, **evaluation.summary()}
    if len(final.pose_sigmas):
        row["pose_calibration"] = error_calibration(evaluation.angular_error_deg, final.pose_sigmas[:, 0], 3)
    return row


def bounds(particles_star: Path, truth_map: Path, diameter: float) -> list[dict]:
    """Both bounds (see the module) for the simulated particles in ``particles_star`` (true
    poses and origins in it) and their true map."""
    truth = read_particles(particles_star)
    picked = truth.replace(euler_deg=np.zeros_like(truth.euler_deg),
                           origins_angstrom=np.zeros_like(truth.origins_angstrom))
    volume, pixel = read_map(truth_map)
    config = RefineConfig(diameter_angstrom=diameter, threads=2)
    mask = particle_mask(truth.box_size, pixel, config)
    oracle = reconstruct_particles(truth, lambda i: load_particle_images(truth, i),
                                   ReconstructConfig(threads=2, mask_diameter_angstrom=diameter))
    resolution = oracle.half_fsc.resolution_angstrom(0.143)
    halves = [fitted_to_truth(h, volume) * mask for h in (oracle.half1, oracle.half2)]
    rows = [bound("perfect reference", np.stack([volume * mask] * 2), resolution, picked, truth, config),
            bound("half oracle", np.stack([halves[1], halves[0]]), resolution, picked, truth, config)]
    for row in rows:
        row["search_resolution_angstrom"] = resolution
    return rows


def print_rows(rows: list[dict], run: dict | None = None) -> None:
    print(f"{'':22s}{'median°':>10s}{'p90°':>10s}{'within 5°':>11s}{'seconds':>10s}")
    for r in rows + ([run] if run else []):
        print(f"{r['bound']:22s}{r['median_angular_error_deg']:10.3f}{r['p90_angular_error_deg']:10.2f}"
              f"{r['fraction_within_5deg']:11.3f}{r.get('seconds', float('nan')):10.1f}")
    if run:
        for r in rows:
            median = run["median_angular_error_deg"] / r["median_angular_error_deg"]
            p90 = run["p90_angular_error_deg"] / r["p90_angular_error_deg"]
            print(f"gap to the {r['bound']}: median x{median:.2f}, p90 x{p90:.2f}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--particles", type=Path, required=True, help="simulated particles STAR (true poses)")
    ap.add_argument("--truth-map", type=Path, required=True)
    ap.add_argument("--run", type=Path, default=None, help="a refine run folder on these particles")
    ap.add_argument("--diameter", type=float, default=160.0)
    ap.add_argument("--json", type=Path, default=None, help="write the rows here")
    args = ap.parse_args()
    rows = bounds(args.particles, args.truth_map, args.diameter)
    run = None
    if args.run is not None:
        refined = read_particles(args.run / "particles.star")
        run = {"bound": f"run {args.run.name}",
               **evaluate_poses(refined, read_particles(args.particles)).summary()}
    print(f"# bounds on {args.particles} ({len(read_particles(args.particles))} particles), search at "
          f"{rows[0]['search_resolution_angstrom']:.2f} Å")
    print_rows(rows, run)
    if args.json:
        args.json.write_text(json.dumps(rows + ([run] if run else []), indent=1, default=float))


if __name__ == "__main__":
    main()
