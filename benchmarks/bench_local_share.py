"""The local passes' GEMM share: what it is, what bounds it, and whether projections could be shared.

Run from the repository root:

    python benchmarks/bench_local_share.py [--boxes 128 256] [--radius-fraction 0.33] [--block 128]

For each box ``D`` (a random map: the cost does not depend on the content), with ``P`` the
scored coefficients inside ``radius_fraction * D`` shells, a block of ``--block`` particles
and one local pass (27 rotations x 9 origins each, as ``cryoalign refine`` searches), it
prints, all in one run beside this machine's sgemm rate:

- **the batched matmul alone**: the ``(B, 9, 2P) @ (B, 2P, 27)`` products at the core of
  :func:`~cryoalign.align.scoring.score_per_particle`, on operands already laid out: the
  share the local passes would reach if everything else cost nothing;
- **scoring on projections already made** (:func:`score_per_particle`: phases, matmul,
  norms);
- **the whole pass** (:func:`~cryoalign.align.search.candidate_scores`: sampling, phases,
  norms and GEMMs) and its GEMM share;
- **how many particles could share projections**: for ``N`` particles of one half with
  uniformly random poses, the mean number of other particles whose ball of half-width
  ``1.8 h`` overlaps a particle's (pose distance below ``3.6 h``) at each local step ``h``,
  counted on random poses and, independently, from the Haar measure of a geodesic ball,
  ``(theta - sin theta) / pi``.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

from measure import best_seconds, gemm_gflops  # noqa: E402

from cryoalign.align.scoring import (  # noqa: E402
    frequency_set,
    particle_terms,
    score_per_particle,
    shift_phases,
    stack_real,
)
from cryoalign.align.search import candidate_scores, project_set, shift_grid  # noqa: E402
from cryoalign.fourier.slicing import prepare_transform  # noqa: E402
from cryoalign.geometry.rotations import geodesic_distance_deg, random_rotations  # noqa: E402
from cryoalign.geometry.so3_grids import local_grid  # noqa: E402

#: the local steps of a 128-px refinement (deg)
STEPS_DEG = (3.76, 1.88, 0.94)


def pass_figures(box: int, radius_fraction: float, block: int, peak: float) -> None:
    """Time one local pass of ``block`` particles at box ``box`` and print its shares."""
    rng = np.random.default_rng(0)
    transform = prepare_transform(rng.standard_normal((box,) * 3).astype(np.float32), 2,
                                  radius_fraction + 1.0 / box)
    freqs = frequency_set(box, radius_fraction * box)
    p = len(freqs.flat_index)
    spectra = (rng.standard_normal((block, box, box // 2 + 1))
               + 1j * rng.standard_normal((block, box, box // 2 + 1))).astype(np.complex64)
    terms = particle_terms(spectra, None, np.ones(box // 2 + 1), freqs)
    offsets, origins = local_grid(np.eye(3), 1.8, 1.0), shift_grid(1.5, 1.0)
    centers = random_rotations(block, rng)
    rotations = np.einsum("bij,kjl->bkil", centers, offsets)
    k, s = len(offsets), len(origins)
    flop = 2.0 * block * s * k * 2 * p + 2.0 * block * k * p            # cross terms + norms
    refs = project_set(transform, rotations, freqs)
    phases = shift_phases(freqs, origins)
    shifted = stack_real(terms.data[:, None, :] * phases[None])                   # (B, S, 2P)
    stacked = np.ascontiguousarray(np.swapaxes(stack_real(refs), 1, 2))           # (B, 2P, K)
    cross = 2.0 * block * s * k * 2 * p
    matmul = best_seconds(lambda: np.matmul(shifted, stacked))
    scoring = best_seconds(lambda: score_per_particle(terms, phases, refs))
    whole = best_seconds(lambda: candidate_scores(terms, transform, freqs, rotations,
                                                  np.zeros((block, 2)), origins))
    print(f"{box:>4} px  P {p:>6}  K {k} x S {s}: the batched matmul alone {matmul * 1e3:6.1f} ms = "
          f"{100 * cross / matmul / 1e9 / peak:4.1f}% of sgemm; scoring on made projections "
          f"{scoring * 1e3:6.1f} ms = {100 * flop / scoring / 1e9 / peak:4.1f}%; the whole pass "
          f"{whole * 1e3:6.1f} ms = {100 * flop / whole / 1e9 / peak:4.1f}% (sampling "
          f"{100 * (1 - scoring / whole):.0f}% of it)")


def sharing_figures(particles: tuple[int, ...]) -> None:
    """Mean number of other particles whose local ball overlaps a particle's, per step."""
    rng = np.random.default_rng(1)
    sample = random_rotations(2000, rng)
    for h in STEPS_DEG:
        theta = np.radians(2 * 1.8 * h)                         # two balls' radii
        fraction = (theta - np.sin(theta)) / np.pi              # Haar measure of the geodesic ball
        others = random_rotations(20000, rng)
        counted = np.mean([np.mean(geodesic_distance_deg(np.broadcast_to(r, others.shape), others)
                                   < 2 * 1.8 * h) for r in sample[:200]])
        row = "  ".join(f"N {n:>6}: {fraction * (n - 1):8.3f}" for n in particles)
        print(f"step {h:5.2f}°  ball {1.8 * h:5.2f}°  overlap fraction {fraction:.2e} "
              f"(counted on random poses {counted:.2e})  overlapping particles per particle  {row}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--boxes", type=int, nargs="+", default=[128, 256])
    ap.add_argument("--radius-fraction", type=float, default=0.33,
                    help="scored radius as a fraction of the box (0.33: 42 shells at 128 px)")
    ap.add_argument("--block", type=int, default=128, help="particles scored at once (128)")
    args = ap.parse_args()
    before = gemm_gflops()
    print(f"# one local pass (27 rotations x 9 origins per particle, {args.block} particles); "
          f"sgemm {before:.1f} GFLOP/s")
    for box in args.boxes:
        pass_figures(box, args.radius_fraction, args.block, before)
    print(f"# sgemm after: {gemm_gflops():.1f} GFLOP/s")
    print("# projections one particle's ball could share with others (particles of one half, random poses):")
    sharing_figures((1000, 10_000, 50_000))


if __name__ == "__main__":
    main()
