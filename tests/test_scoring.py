"""E-step score and searches: GEMM formulation against a direct sum; recovery of known poses."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from cryoalign.align.oversampling import oversampled_lattice, oversampled_posterior_mean, significant_cells
from cryoalign.align.scoring import (
    ParticleTerms,
    frequency_set,
    particle_terms,
    reference_block,
    score_against_set,
    score_per_particle,
    shift_phases,
    shifted_particles,
)
from cryoalign.align.search import global_search, local_search, project_set, shift_grid
from cryoalign.fourier.slicing import prepare_transform
from cryoalign.fourier.transforms import rfft_centered
from cryoalign.geometry.rotations import euler_to_matrix, geodesic_distance_deg
from cryoalign.geometry.so3_grids import healpix_grid, local_grid
from cryoalign.simulate.particles2d import SPAConfig, clean_images, random_particle_set


def test_gemm_score_equals_direct_sum(rng):
    d = 16
    f = frequency_set(d, 6)
    spectra = rng.standard_normal((3, d, d // 2 + 1)) + 1j * rng.standard_normal((3, d, d // 2 + 1))
    ctf = rng.uniform(-1, 1, (3, d, d // 2 + 1))
    inv = rng.uniform(0.5, 2, d // 2 + 1)
    refs = rng.standard_normal((5, f.points.shape[0])) + 1j * rng.standard_normal((5, f.points.shape[0]))
    origins = rng.uniform(-2, 2, (4, 2))
    terms = particle_terms(spectra, ctf, inv, f)
    got = score_against_set(terms, shifted_particles(terms, shift_phases(f, origins)),
                            reference_block(refs)).transpose(1, 2, 0)            # (B, S, M)
    own = np.ascontiguousarray(np.broadcast_to(refs, (3,) + refs.shape), dtype=np.complex64)
    per_particle = score_per_particle(terms, shift_phases(f, origins), own)    # (B, S, K)
    for b in range(3):
        x = spectra[b].ravel()[f.flat_index]
        c = ctf[b].ravel()[f.flat_index]
        w = inv[f.shell]
        for s in range(4):
            ph = np.exp(-2j * np.pi * (f.points[:, 0] * origins[s, 0] + f.points[:, 1] * origins[s, 1]))
            for m in range(5):
                num = np.real(np.sum(c * x * ph * np.conj(refs[m]) * w))
                den = np.sqrt(np.sum(c * c * np.abs(refs[m]) ** 2 * w))
                assert abs(got[b, s, m] - num / den) < 1e-3 * abs(num / den) + 1e-4
                assert abs(per_particle[b, s, m] - num / den) < 1e-3 * abs(num / den) + 1e-4


def test_frequency_set_has_no_hermitian_duplicates():
    f = frequency_set(32, 15)
    k = f.points[:, :2]
    mirrored = {tuple(np.round(-p * 32).astype(int)) for p in k}
    assert not mirrored & {tuple(np.round(p * 32).astype(int)) for p in k}
    assert np.all(np.linalg.norm(k, axis=1) * 32 <= 15 + 1e-9)


def _particles(phantom, euler, origins_angstrom, pixel=2.0):
    p = random_particle_set(SPAConfig(n_particles=len(euler)), phantom.shape[0], pixel,
                            np.random.default_rng(0))
    p = p.replace(euler_deg=np.asarray(euler, float), origins_angstrom=np.asarray(origins_angstrom, float))
    return p, clean_images(phantom, p)


def test_global_search_recovers_on_grid_poses_and_origins(phantom_48):
    grid_euler, _ = healpix_grid(1)
    grid = euler_to_matrix(grid_euler)
    pick = np.array([3, 100, 400])
    origins_px = np.array([[1.0, -2.0], [0.0, 0.0], [-3.0, 1.0]])
    p, imgs = _particles(phantom_48, grid_euler[pick], origins_px * 2.0)
    f = frequency_set(48, 12)
    from cryoalign.optics.ctf import ctf_2d
    terms = particle_terms(rfft_centered(imgs, 2), ctf_2d(p.ctf, 48, 2.0), np.ones(25), f)
    t = prepare_transform(phantom_48)
    est = global_search(terms, grid, reference_block(project_set(t, grid, f)), shift_grid(3.2, 1.0), f,
                        top_k=3)
    assert np.all(geodesic_distance_deg(est.rotations[:, 0], grid[pick]) < 1e-6)
    np.testing.assert_allclose(est.origins_px[:, 0], origins_px)
    assert np.all(np.diff(est.scores, axis=1) <= 0)                  # best first


def test_local_search_refines_a_perturbed_pose(phantom_48):
    true = Rotation.random(4, random_state=3).as_matrix()
    from cryoalign.geometry.rotations import matrix_to_euler
    p, imgs = _particles(phantom_48, matrix_to_euler(true), np.zeros((4, 2)))
    f = frequency_set(48, 20)
    from cryoalign.optics.ctf import ctf_2d
    terms = particle_terms(rfft_centered(imgs, 2), ctf_2d(p.ctf, 48, 2.0), np.ones(25), f)
    axes = np.array([[1, 0, 0], [0, 1, 0], [0, 0, 1], [1, 1, 0]]) / np.sqrt([[1], [1], [1], [2]])
    start = true @ Rotation.from_rotvec(np.radians(3.0) * axes).as_matrix()
    t = prepare_transform(phantom_48)
    rot, org = start, np.full((4, 2), 0.4)
    for step in (2.0, 1.0, 0.5, 0.25):
        est = local_search(terms, t, f, rot, org, local_grid(np.eye(3), 1.8 * step, step),
                           shift_grid(0.3, 0.1))
        rot, org = est.rotations, est.origins_px
    assert np.all(geodesic_distance_deg(rot, true) < 0.5)
    assert np.all(np.linalg.norm(org, axis=1) < 0.15)


def test_shift_grid_is_a_disc_centre_first():
    g = shift_grid(2.0, 1.0)
    assert tuple(g[0]) == (0.0, 0.0) and len(g) == 13
    assert np.all(np.hypot(g[:, 0], g[:, 1]) <= 2.0)


def test_local_search_in_blocks_equals_one_block(phantom_48):
    """Bounding memory by scoring particles in blocks must not change any result."""
    from cryoalign.fourier.slicing import extract_slices
    from cryoalign.geometry.rotations import random_rotations
    volume = phantom_48
    d = volume.shape[0]
    transform = prepare_transform(volume, 2)
    rng = np.random.default_rng(4)
    rot = random_rotations(7, rng)
    spectra = extract_slices(transform, rot) + 0.5 * (rng.standard_normal((7, d, d // 2 + 1))
                                                      + 1j * rng.standard_normal((7, d, d // 2 + 1)))
    freqs = frequency_set(d, 10)
    terms = particle_terms(spectra, None, np.ones(d), freqs)
    offsets = local_grid(np.eye(3), 6.0, 3.0)
    args = (terms, transform, freqs, rot, np.zeros((7, 2)), offsets, shift_grid(1.0, 1.0), 3)
    whole = local_search(*args)
    blocked = local_search(*args, max_coefficients=2 * len(offsets) * len(freqs.flat_index))
    np.testing.assert_array_equal(whole.rotations, blocked.rotations)
    np.testing.assert_array_equal(whole.origins_px, blocked.origins_px)
    np.testing.assert_allclose(whole.scores, blocked.scores, rtol=1e-6)


def _random_terms_and_references(rng, d: int, b: int, m: int, radius: float):
    """Score factors of ``b`` random ``d``-px spectra with random CTFs and ``m`` random
    reference projections, at the coefficients within ``radius`` shells."""
    freqs = frequency_set(d, radius)
    grid = (b, d, d // 2 + 1)
    spectra = (rng.standard_normal(grid) + 1j * rng.standard_normal(grid)).astype(np.complex64)
    terms = particle_terms(spectra, rng.random(grid).astype(np.float32), np.ones(d), freqs)
    p = len(freqs.flat_index)
    y = (rng.standard_normal((m, p)) + 1j * rng.standard_normal((m, p))).astype(np.complex64)
    return freqs, terms, y


@pytest.mark.parametrize("with_coverage", [False, True])
def test_jax_kernel_equals_the_numpy_kernel(rng, with_coverage):
    """The XLA kernel (padded to shape buckets) must give the BLAS kernel's best scores
    and origins; shapes are deliberately off the buckets."""
    from cryoalign.align.jax_scoring import best_origin_scores_jax
    from cryoalign.align.scoring import best_origin_scores
    freqs, terms, y = _random_terms_and_references(rng, 32, 5, 37, 9)
    m, p = y.shape
    cover = (rng.random((m, p)) > 0.3).astype(np.float32) if with_coverage else None
    shifted = shifted_particles(terms, shift_phases(freqs, shift_grid(1.5, 1.0)))
    block = reference_block(y, cover)
    value, arg = best_origin_scores(terms, shifted, block)
    jvalue, jarg = best_origin_scores_jax(terms, shifted, block)
    np.testing.assert_allclose(jvalue, value, rtol=1e-4, atol=1e-5)
    np.testing.assert_array_equal(jarg, arg)


@pytest.mark.parametrize("with_coverage", [False, True])
def test_jax_local_scores_equal_the_numpy_path(rng, with_coverage):
    """Each particle's own candidates, sampled and scored by the XLA kernel, must score as
    project_set + score_per_particle do (subtomograms: restricted to a wedge's coverage);
    sizes are deliberately off the buckets."""
    from cryoalign.align.coverage import coverage_from_centered_volume, coverage_transform, sample_coverage
    from cryoalign.align.jax_scoring import local_scores_jax
    from cryoalign.fourier.frequencies import centered_frequencies
    from cryoalign.optics.wedge import wedge_mask
    from cryoalign.types import TiltGeometry
    d, b, k = 16, 7, 5
    ndim = 3 if with_coverage else 2
    transform = prepare_transform(rng.standard_normal((d, d, d)), 2)
    freqs = frequency_set(d, 6, ndim)
    p = len(freqs.flat_index)
    rotations = Rotation.random(b * k, random_state=rng).as_matrix().reshape(b, k, 3, 3)
    data = (rng.standard_normal((b, p)) + 1j * rng.standard_normal((b, p))).astype(np.complex64)
    terms = ParticleTerms(data, *rng.uniform(0.1, 1, (2, b, p)).astype(np.float32))
    phases = shift_phases(freqs, shift_grid(1.5, 1.0, ndim))
    coverage = seen = None
    if with_coverage:
        wedge = wedge_mask(centered_frequencies((d, d, d)), TiltGeometry(-50.0, 40.0, axis_angle_deg=20.0))
        coverage = coverage_transform(coverage_from_centered_volume(wedge, 2), 2)
        seen = sample_coverage(coverage, rotations.reshape(-1, 3, 3), freqs.points).reshape(b, k, p)
        assert 0.2 < seen.mean() < 0.9                      # the wedge removes part of each candidate
    expected = score_per_particle(terms, phases, project_set(transform, rotations.reshape(-1, 3, 3), freqs)
                                  .reshape(b, k, p), seen)
    got = local_scores_jax(terms, phases, transform, rotations, freqs, coverage)
    assert got.shape == expected.shape == (b, len(phases), k)
    np.testing.assert_allclose(got, expected, rtol=1e-4, atol=1e-4 * np.abs(expected).max())


def test_best_origin_scores_is_the_max_of_the_full_score_tensor(rng):
    from cryoalign.align.scoring import best_origin_scores
    freqs, terms, y = _random_terms_and_references(rng, 32, 4, 9, 8)
    m, p = y.shape
    for cover in (None, (rng.random((m, p)) > 0.3).astype(np.float32)):
        block = reference_block(y, cover)
        shifted = shifted_particles(terms, shift_phases(freqs, shift_grid(2.0, 1.0)))
        full = score_against_set(terms, shifted, block)                       # (M, B, S)
        value, arg = best_origin_scores(terms, shifted, block)
        np.testing.assert_array_equal(arg, np.argmax(full, axis=2))
        np.testing.assert_allclose(value, full.max(axis=2), rtol=1e-6)


def _noisy_sections(phantom, n: int, noise: float, seed: int):
    """``n`` central sections of ``phantom`` at random poses plus complex white noise: the
    transform, scoring frequencies, particle terms, true rotations and the generator."""
    from cryoalign.fourier.slicing import extract_slices
    from cryoalign.geometry.rotations import random_rotations
    d = phantom.shape[0]
    transform = prepare_transform(phantom, 2)
    rng = np.random.default_rng(seed)
    truth = random_rotations(n, rng)
    spectra = extract_slices(transform, truth) + noise * (rng.standard_normal((n, d, d // 2 + 1))
                                                          + 1j * rng.standard_normal((n, d, d // 2 + 1)))
    freqs = frequency_set(d, 12)
    return transform, freqs, particle_terms(spectra, None, np.full(d, 1e-3), freqs), truth, rng


def _every_candidate(terms, transform, freqs, start, origins, rot_offsets, shift_offsets, prior_mean):
    """Candidates ``(B, K, 3, 3)``, their scores ``(B, S, K)`` computed one by one, and each
    candidate's angle from ``prior_mean`` ``(B, K)`` by scipy."""
    candidates = np.einsum("bij,kjl->bkil", start, rot_offsets)
    refs = project_set(transform, candidates.reshape(-1, 3, 3), freqs).reshape(len(start), len(rot_offsets),
                                                                               -1)
    s = score_per_particle(terms.recentred(shift_phases(freqs, origins)), shift_phases(freqs, shift_offsets),
                           refs)
    theta = np.array([[Rotation.from_matrix(c @ m.T).magnitude() for c in cs]
                      for cs, m in zip(candidates, prior_mean)])
    return candidates, s, theta


def test_local_search_prior_ranks_by_likelihood_minus_the_vmf_penalty(phantom_48):
    """With a prior, the chosen candidate maximises ``s^2/2 - kappa (1 - cos theta)``
    computed here from the scores of every candidate and scipy's angles; a flat prior
    (kappa 0) changes nothing, a very tight one keeps the prior mean."""
    transform, freqs, terms, truth, rng = _noisy_sections(phantom_48, 6, 3.0, 8)
    offsets = local_grid(np.eye(3), 9.0, 3.0)
    start = truth @ Rotation.from_rotvec(np.radians(4.0) * rng.normal(size=(6, 3)) / np.sqrt(3)).as_matrix()
    mean = start @ offsets[5]                        # the prior is centred on one candidate
    origins = np.zeros((6, 2))
    args = (terms, transform, freqs, start, origins, offsets, np.zeros((1, 2)))
    plain = local_search(*args)
    flat = local_search(*args, prior=(mean, 0.0))
    np.testing.assert_array_equal(plain.rotations, flat.rotations)
    candidates, s, theta = _every_candidate(*args, mean)
    s = s[:, 0, :]                                   # one origin
    for width_deg in (2.0, 5.0):
        kappa = 1.0 / np.radians(width_deg) ** 2
        est = local_search(*args, prior=(mean, kappa))
        best = np.argmax(0.5 * np.maximum(s, 0) ** 2 - kappa * (1 - np.cos(theta)), axis=1)
        np.testing.assert_allclose(est.rotations, candidates[np.arange(6), best], atol=1e-12)
        np.testing.assert_allclose(est.scores, s[np.arange(6), best], rtol=1e-5)
        if width_deg == 2.0:                         # this prior moves some choices
            assert np.any(geodesic_distance_deg(est.rotations, plain.rotations) > 1.0)
    tight = local_search(*args, prior=(mean, 1e9))
    np.testing.assert_allclose(tight.rotations, mean, atol=1e-9)


def test_oversampled_posterior_mean_is_the_weighted_mean_of_every_fine_candidate(phantom_48):
    """With ``fraction = 1`` the oversampled pass weighs the whole fine lattice (the local
    passes' ball and origin disc): its pose is scipy's weighted rotation mean and the
    weighted mean origin of all those candidates, with weights ``exp(s^2/2)`` (times the
    prior's ``exp(-kappa (1 - cos theta))``) from scores computed here one candidate at a
    time. With RELION's 0.999 and a sharp posterior it scores fewer candidates and lands
    within 0.1 deg (5% of the step) of that."""
    transform, freqs, terms, truth, rng = _noisy_sections(phantom_48, 5, 4.0, 9)
    turn = Rotation.from_rotvec([0.01, -0.02, 0.015]).as_matrix()
    lattice = oversampled_lattice(turn, 2.0, 6.0, 0.3, 0.6)
    np.testing.assert_array_equal(lattice.rotations, turn @ local_grid(np.eye(3), 6.0, 2.0))
    np.testing.assert_array_equal(lattice.origins, shift_grid(0.6, 0.3))
    start = truth @ Rotation.from_rotvec(np.radians(2.0) * rng.normal(size=(5, 3))).as_matrix()
    origins = rng.uniform(-0.5, 0.5, (5, 2))
    args = (terms, transform, freqs, start, origins)
    candidates, s, theta = _every_candidate(*args, lattice.rotations, lattice.origins, start)  # (B, S, K)
    for kappa in (None, 1.0 / np.radians(1.5) ** 2):
        prior = 0.0 if kappa is None else kappa * (1 - np.cos(theta))[:, None, :]
        log_w = 0.5 * np.maximum(s, 0) ** 2 - prior
        w = np.exp(log_w - log_w.max(axis=(1, 2), keepdims=True))
        w /= w.sum(axis=(1, 2), keepdims=True)
        given = None if kappa is None else (start, kappa)
        mean = oversampled_posterior_mean(*args, lattice, fraction=1.0, prior=given)
        for b in range(5):
            expect = Rotation.from_matrix(candidates[b]).mean(weights=w[b].sum(axis=0)).as_matrix()
            np.testing.assert_allclose(mean.estimate.rotations[b], expect, atol=1e-6)
        mean_shift = np.einsum("bs,sd->bd", w.sum(axis=2), lattice.origins)
        np.testing.assert_allclose(mean.estimate.origins_px, origins + mean_shift, atol=1e-6)
        np.testing.assert_allclose(mean.estimate.scores, s.reshape(5, -1).max(axis=1), rtol=1e-6)
    for scale in (300.0, 1000.0):                       # posteriors narrower than the ball
        full = oversampled_posterior_mean(*args, lattice, fraction=1.0, likelihood_scale=scale)
        adaptive = oversampled_posterior_mean(*args, lattice, fraction=0.999, likelihood_scale=scale)
        assert sum(n * k for n, _, k in adaptive.blocks[1:]) < 0.7 * 5 * len(lattice.rotations)
        # within 5% of the 2-deg step of the full lattice's mean
        assert np.all(geodesic_distance_deg(adaptive.estimate.rotations, full.estimate.rotations) < 0.1)
        np.testing.assert_allclose(adaptive.estimate.origins_px, full.estimate.origins_px, atol=0.015)
    best = candidates[np.arange(5), np.argmax(s.max(axis=1), axis=1)]
    assert np.all(geodesic_distance_deg(mean.estimate.rotations, best) > 1e-3)     # not the argmax


def test_oversampled_lattice_coarse_points_and_cells():
    """Coarse points are the fine points ``2 h`` apart (all-even multiples of the step) and
    each coarse point's cell holds the fine points within one step along every axis
    (checked on the rotation vectors by scipy); the coarse origins are the fine origins
    ``2 h_o`` apart."""
    h = 1.0
    lattice = oversampled_lattice(np.eye(3), h, 4.0, 0.25, 0.75)
    v = Rotation.from_matrix(lattice.rotations).as_rotvec() / np.radians(h)       # in steps
    assert len(v) == 257 and len(lattice.coarse) == 33
    np.testing.assert_allclose(v[lattice.coarse] / 2, np.rint(v[lattice.coarse] / 2), atol=1e-9)
    gap = np.abs(v[lattice.coarse][:, None] - v[None]).max(axis=2)               # Chebyshev, steps
    np.testing.assert_array_equal(lattice.cells, gap < 1 + 1e-9)
    assert np.all(lattice.cells.any(axis=0))                                      # every point in a cell
    o = lattice.origins[lattice.coarse_origins] / 0.5
    np.testing.assert_allclose(o, np.rint(o), atol=1e-9)
    assert len(lattice.coarse_origins) == 9 and len(lattice.origins) == 29


def test_significant_cells_are_the_fewest_largest_holding_the_fraction(rng):
    """Against a direct count: sorted descending, cells are kept until their running sum
    first reaches the fraction."""
    mass = rng.dirichlet(np.full(12, 0.3), size=40)
    for fraction in (0.5, 0.9, 0.999, 1.0):
        keep = significant_cells(mass, fraction)
        for m, k in zip(mass, keep):
            ranked = np.sort(m)[::-1]
            n = min(int(np.searchsorted(np.cumsum(ranked), fraction)) + 1, len(m))
            assert k.sum() == n
            assert m[k].min() >= m[~k].max(initial=0.0)


def test_top_k_merge_keeps_the_order_of_a_stable_sort_of_all_scores(rng):
    """The global search's running top-K over blocks of orientations must be what one
    stable sort of every score would keep (ties included: scores rounded to 0.1)."""
    from cryoalign.align.search import _merge_top_k
    for _ in range(30):
        b, k, n_blocks, mb = 7, int(rng.integers(1, 6)), 4, int(rng.integers(3, 20))
        values = [np.round(rng.normal(size=(mb, b)), 1).astype(np.float32) for _ in range(n_blocks)]
        origins = [rng.integers(0, 9, (mb, b)) for _ in range(n_blocks)]
        best = np.full((b, k), -np.inf)
        best_m, best_s = np.zeros((b, k), np.int64), np.zeros((b, k), np.int64)
        for t in range(n_blocks):
            _merge_top_k(best, best_m, best_s, values[t], origins[t], t * mb)
        every = np.concatenate([v.T for v in values], 1).astype(np.float64)
        order = np.argsort(-every, axis=1, kind="stable")[:, :k]
        np.testing.assert_array_equal(best_m, order)
        np.testing.assert_array_equal(best, np.take_along_axis(every, order, 1))
        every_origin = np.concatenate([o.T for o in origins], 1)
        np.testing.assert_array_equal(best_s, np.take_along_axis(every_origin, order, 1))


def test_stacked_matmul_is_the_products_and_does_not_depend_on_the_workers(rng):
    """The local search's stacked GEMM (`align/batched_gemm.py`: the stack split over worker
    threads, single-threaded BLAS) is each matrix's product (float64 reference), and bit for
    bit the same whatever the number of workers, for stacks that split and ones too small to."""
    from cryoalign.align.batched_gemm import stacked_matmul
    for b in (3, 40, 129):
        a = rng.standard_normal((b, 49, 2000)).astype(np.float32)
        c = np.swapaxes(rng.standard_normal((b, 30, 2000)).astype(np.float32), 1, 2)
        expected = np.stack([a[i].astype(np.float64) @ c[i].astype(np.float64) for i in range(b)])
        one = stacked_matmul(a, c, workers=1)
        np.testing.assert_allclose(one, expected, rtol=1e-4, atol=2e-3)
        for workers in (2, 3, None):
            assert np.array_equal(stacked_matmul(a, c, workers=workers), one)
