"""Pose search: exhaustive vs pruned (coarse-to-fine) on the same particles, and the
E-step kernel's share of the machine's GEMM peak.

Run from the repository root:

    python benchmarks/bench_search.py [--n 200] [--snr 0.05] [--order 4] [--top-k 1 3 8]

Particles: simulated from the shipped CFTR map (64 px, 3 Å/px, CTF 1-3 µm, origins up to
±3 px, SNR 0.05, seed 7). Reference: the true map (so the comparison is of the searches,
not of the reference). Both searches use the same origins (a ±3 px disc, 1 px step) and
the same scoring radius ``--radius`` shells for their final choice:

- **exhaustive**: every orientation of the HEALPix grid of ``--order`` (order 4: 3.75°,
  294,912 orientations) x every origin, the best kept;
- **pruned**: what ``cryoalign refine`` does in a global iteration: the order-2 grid (15°,
  4,608 orientations) x every origin at the radius the 15° step can use (11 shells),
  keeping the ``K`` best orientations, then local balls of half-width 1.8 steps at
  7.5° and 3.75° around them (27 rotations x 3 x 3 origins each), the best kept.

Printed: scores evaluated, wall time, the speed-up, how many chosen poses differ from the
exhaustive choice by more than one final step (3.75°; for the JAX kernel's exhaustive
search, by more than 0.01°, i.e. at all) and by more than two steps, for how many
particles the pruned search's best score is at least the exhaustive one's (the pruned
search ends on a finer, shifted lattice, so where it differs it may have found a
better point of the same objective rather than missed the exhaustive optimum), and
each search's median error
against the true poses. Then the GEMM rate of the exhaustive search (which is all GEMM)
as a share of this machine's sgemm and cgemm peaks, measured in the same run.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

from measure import gemm_gflops  # noqa: E402

from cryoalign.align.scoring import frequency_set, particle_terms, reference_block  # noqa: E402
from cryoalign.align.search import global_search, local_search, project_set, shift_grid  # noqa: E402
from cryoalign.density.phantom import load_phantom  # noqa: E402
from cryoalign.fourier.slicing import prepare_transform  # noqa: E402
from cryoalign.geometry.rotations import euler_to_matrix, geodesic_distance_deg  # noqa: E402
from cryoalign.geometry.so3_grids import healpix_grid, local_grid  # noqa: E402
from cryoalign.io.relion import load_particle_images, read_particles  # noqa: E402
from cryoalign.refinement.estep import score_cost  # noqa: E402
from cryoalign.refinement.noise_model import mean_power_whitening  # noqa: E402
from cryoalign.refinement.particle_data import SingleParticleData  # noqa: E402
from cryoalign.runs.datasets import write_spa_dataset  # noqa: E402
from cryoalign.simulate.particles2d import SPAConfig  # noqa: E402


def exhaustive(terms, transform, freqs, order: int, origins, block: int = 16384,
               kernel: str = "numpy"):
    """Best (rotation, origin, score) over the whole grid, block by block; and its cost."""
    grid = euler_to_matrix(healpix_grid(order)[0])
    best_score = np.full(len(terms.data), -np.inf)
    best_rot = np.zeros((len(terms.data), 3, 3))
    best_org = np.zeros((len(terms.data), 2))
    for start in range(0, len(grid), block):
        rot = grid[start:start + block]
        est = global_search(terms, rot, reference_block(project_set(transform, rot, freqs)),
                            origins, freqs, top_k=1, kernel=kernel)
        better = est.scores[:, 0] > best_score
        best_score[better] = est.scores[better, 0]
        best_rot[better] = est.rotations[better, 0]
        best_org[better] = est.origins_px[better, 0]
    return best_rot, best_score, score_cost(len(terms.data), len(origins), len(grid), len(freqs.flat_index))


def pruned(model, idx, inv_sigma2, transform, freqs, origins, top_k: int):
    """Order-2 global search at 11 shells keeping ``top_k``, then local balls at 7.5°
    and 3.75° at the full radius; the refine E-step's global iteration."""
    data = model.prepare(idx)
    gfreqs = frequency_set(64, 11)
    grid = euler_to_matrix(healpix_grid(2)[0])
    gterms = particle_terms(data.spectra, data.weights, inv_sigma2, gfreqs)
    cand = global_search(gterms, grid, reference_block(project_set(transform, grid, gfreqs)),
                         origins, gfreqs, top_k)
    scores, flop = score_cost(len(idx), len(origins), len(grid), len(gfreqs.flat_index))
    terms = particle_terms(data.spectra, data.weights, inv_sigma2, freqs)
    p = len(freqs.flat_index)
    ball = local_grid(np.eye(3), 1.8 * 7.5, 7.5)
    small = shift_grid(0.75, 0.5)
    est = local_search(terms.repeat(top_k), transform, freqs, cand.rotations.reshape(-1, 3, 3),
                       cand.origins_px.reshape(-1, 2), ball, small)
    s, f = score_cost(len(idx) * top_k, len(small), len(ball), p)
    scores, flop = scores + s, flop + f
    pick = np.arange(len(idx)) * top_k + np.argmax(est.scores.reshape(-1, top_k), axis=1)
    ball = local_grid(np.eye(3), 1.8 * 3.75, 3.75)
    est = local_search(terms, transform, freqs, est.rotations[pick], est.origins_px[pick], ball,
                       shift_grid(0.75, 0.5))
    s, f = score_cost(len(idx), len(small), len(ball), p)
    return est.rotations, est.scores, (scores + s, flop + f)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--n", type=int, default=200)
    ap.add_argument("--snr", type=float, default=0.05)
    ap.add_argument("--order", type=int, default=4, help="HEALPix order of the exhaustive grid (4)")
    ap.add_argument("--radius", type=float, default=16.0, help="final scoring radius, shells (16)")
    ap.add_argument("--top-k", type=int, nargs="+", default=[1, 3, 8])
    args = ap.parse_args()
    volume, pixel = load_phantom()
    work = Path(tempfile.mkdtemp(prefix="bench_search_"))
    write_spa_dataset(work, volume, pixel, SPAConfig(n_particles=args.n, snr=args.snr,
                                                     max_shift_px=3.0, seed=7,
                                                     defocus_range_angstrom=(10000.0, 30000.0)))
    particles = read_particles(work / "particles.star")
    model = SingleParticleData(particles, lambda i: load_particle_images(particles, i), 160.0)
    inv_sigma2 = mean_power_whitening(model, 128)
    idx = np.arange(len(particles))
    truth = euler_to_matrix(particles.euler_deg)
    transform = prepare_transform(volume, 2)
    freqs = frequency_set(64, args.radius)
    origins = shift_grid(3.0, 1.0)
    data = model.prepare(idx)
    terms = particle_terms(data.spectra, data.weights, inv_sigma2, freqs)
    t = time.perf_counter()
    ex_rot, ex_best, (ex_scores, ex_flop) = exhaustive(terms, transform, freqs, args.order, origins)
    ex_wall = time.perf_counter() - t
    t = time.perf_counter()                         # XLA compilation (~1 s) included
    jax_rot, _, _ = exhaustive(terms, transform, freqs, args.order, origins, kernel="jax")
    jax_wall = time.perf_counter() - t
    sgemm, cgemm = gemm_gflops(), gemm_gflops(complex_valued=True)
    step = 60.0 / 2 ** args.order
    print(f"# search benchmark: {args.n} particles, 64 px, SNR {args.snr}, true map as reference, "
          f"origins ±3 px step 1 ({len(origins)}), final radius {args.radius:g} shells")
    print(f"{'search':<28}{'scores':>12}{'wall s':>10}{'speed-up':>10}{'differ':>8}{'> 2 st':>8}"
          f"{'score >=':>10}{'median err°':>13}")
    err = np.median(geodesic_distance_deg(ex_rot, truth))
    print(f"{f'exhaustive order {args.order} ({step:g}°)':<28}{ex_scores:>12.3g}{ex_wall:>10.1f}"
          f"{1.0:>10.2f}{'-':>8}{'-':>8}{'-':>10}{err:>13.2f}")
    print(f"{'exhaustive, jax kernel':<28}{ex_scores:>12.3g}{jax_wall:>10.1f}{ex_wall / jax_wall:>10.2f}"
          f"{int(np.sum(geodesic_distance_deg(jax_rot, ex_rot) > 0.01)):>8d}{'':>18}"
          f"{np.median(geodesic_distance_deg(jax_rot, truth)):>13.2f}")
    for k in args.top_k:
        t = time.perf_counter()
        rot, best, (scores, _) = pruned(model, idx, inv_sigma2, transform, freqs, origins, k)
        wall = time.perf_counter() - t
        apart = geodesic_distance_deg(rot, ex_rot)
        differ, far = int(np.sum(apart > step)), int(np.sum(apart > 2 * step))
        at_least = int(np.sum(best >= ex_best - 1e-4 * np.abs(ex_best)))
        print(f"{f'pruned, keep {k}':<28}{scores:>12.3g}{wall:>10.1f}{ex_wall / wall:>10.2f}"
              f"{differ:>8d}{far:>8d}{at_least:>10d}{np.median(geodesic_distance_deg(rot, truth)):>13.2f}")
    rate = ex_flop / ex_wall / 1e9
    print(f"exhaustive search kernel: {ex_scores / ex_wall:.3g} scores/s, {rate:.1f} GFLOP/s = "
          f"{100 * rate / sgemm:.0f}% of sgemm {sgemm:.1f} GFLOP/s, {100 * rate / cgemm:.0f}% of "
          f"cgemm {cgemm:.1f} GFLOP/s (projections included in the wall time); jax kernel "
          f"{ex_flop / jax_wall / 1e9:.1f} GFLOP/s")


if __name__ == "__main__":
    main()
