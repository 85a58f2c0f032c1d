"""Fourier insertion: projections (with shifts and CTFs) reconstruct the map they came from."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from cryoalign.fourier.slicing import extract_slices, prepare_transform, rotated_spectra
from cryoalign.fourier.transforms import rfft_centered
from cryoalign.reconstruct.backproject import Accumulator, insert_images, insert_volumes, reconstruct_map
from cryoalign.reconstruct.pipeline import ReconstructConfig, half_subsets, reconstruct_particles
from cryoalign.simulate.particles2d import SPAConfig, clean_images, random_particle_set
from cryoalign.validate.fsc import fsc

D = 48


def inside_sphere(d):
    g = np.arange(d) - d // 2
    z, y, x = np.meshgrid(g, g, g, indexing="ij")
    return x ** 2 + y ** 2 + z ** 2 < (0.45 * d) ** 2


def test_projections_reconstruct_the_map(phantom_48):
    rots = Rotation.random(1500, random_state=1).as_matrix()
    spectra = extract_slices(prepare_transform(phantom_48), rots)
    for threads in (1, 2):
        acc = Accumulator.empty(D, 2, threads)
        insert_images(acc, rots, spectra, None)
        rec = reconstruct_map(acc)
        curve = fsc(rec, phantom_48, 1.0)
        assert curve.values[: int(0.9 * D / 2)].min() > 0.97
        m = inside_sphere(D)
        assert np.corrcoef(rec[m], phantom_48[m])[0, 1] > 0.995
        assert abs(rec[m].std() / phantom_48[m].std() - 1) < 0.03      # absolute scale kept


def test_shifted_ctf_particles_reconstruct_through_the_pipeline(phantom_48):
    config = SPAConfig(n_particles=1200, max_shift_px=4.0, snr=None)
    particles = random_particle_set(config, D, 2.0, np.random.default_rng(4))
    images = clean_images(phantom_48, particles)
    result = reconstruct_particles(particles, lambda i: images[i],
                                   ReconstructConfig(chunk_size=100, threads=2))
    c = fsc(result.full, phantom_48, 2.0)
    assert c.values[: int(2 / 3 * D / 2)].min() > 0.95
    assert result.half_fsc.values[: int(2 / 3 * D / 2)].min() > 0.9
    assert set(np.unique(result.subsets)) == {1, 2}


def test_full_coverage_subtomograms_reconstruct_the_map(phantom_48):
    d = 32
    vol = phantom_48[8:40, 8:40, 8:40]
    rots = Rotation.random(40, random_state=2).as_matrix()
    t = prepare_transform(vol)
    acc = Accumulator.empty(d, 2)
    from cryoalign.fourier.transforms import irfft_centered
    for r in rots:
        sub = irfft_centered(rotated_spectra(t, r[None])[0], (d, d, d))
        padded = np.zeros((2 * d,) * 3)
        padded[d // 2:d // 2 + d, d // 2:d // 2 + d, d // 2:d // 2 + d] = sub
        spec = rfft_centered(padded, 3)[None]
        insert_volumes(acc, r[None], spec, np.ones(spec.shape))
    rec = reconstruct_map(acc)
    m = inside_sphere(d)
    assert np.corrcoef(rec[m], vol[m])[0, 1] > 0.99


def test_half_subsets_follow_star_then_share_every_micrograph():
    config = SPAConfig(n_particles=40)
    p = random_particle_set(config, 16, 1.0, np.random.default_rng(0))
    given = p.replace(random_subset=np.arange(40) % 2 + 1)
    np.testing.assert_array_equal(half_subsets(given, 0), np.arange(40) % 2 + 1)
    # the cases of issue 16: 28/1/1 particles per micrograph, and two tomograms of 150
    for sizes in ((28, 1, 1), (150, 150), (5,) * 8, (7, 3, 1, 1, 1)):
        mics = np.repeat([f"mic{k}" for k in range(len(sizes))], sizes)
        n = len(mics)
        q = random_particle_set(SPAConfig(n_particles=n), 16, 1.0, np.random.default_rng(1))
        split = half_subsets(q.replace(extra={"rlnMicrographName": mics}), 3)
        counts = np.bincount(split, minlength=3)[1:]
        assert abs(counts[0] - counts[1]) <= 1, (sizes, counts)
        for m in np.unique(mics):                  # every micrograph in both halves
            per = np.bincount(split[mics == m], minlength=3)[1:]
            assert abs(per[0] - per[1]) <= 1, (sizes, m, per)
        again = half_subsets(q.replace(extra={"rlnMicrographName": mics}), 3)
        np.testing.assert_array_equal(split, again)                    # seeded
        other = half_subsets(q.replace(extra={"rlnMicrographName": mics}), 4)
        assert n < 4 or not np.array_equal(split, other)
        both = {"rlnTomoName": mics, "rlnMicrographName": mics[::-1]}
        tomo = half_subsets(q.replace(extra=both), 3)
        np.testing.assert_array_equal(tomo, split)               # rlnTomoName first


@pytest.mark.parametrize("subset, words", [(np.full(6, 1), "none in half 2"),
                                           (np.array([1, 2, 1, 0, 2, 1]), "expected 1 or 2")])
def test_half_subsets_refuse_what_cannot_be_split(subset, words):
    from cryoalign.errors import InputError
    p = random_particle_set(SPAConfig(n_particles=6), 16, 1.0, np.random.default_rng(0))
    with pytest.raises(InputError, match=words):
        half_subsets(p.replace(random_subset=subset), 0)
    with pytest.raises(InputError, match="at least 2"):
        half_subsets(p.take(slice(0, 1)), 0)


def test_the_sums_do_not_depend_on_the_number_of_insertion_threads(phantom_48):
    """Each thread owns a slab of z planes and adds the particles in order: the same
    float operations in the same order for any thread count."""
    rots = Rotation.random(200, random_state=5).as_matrix()
    spectra = extract_slices(prepare_transform(phantom_48), rots)
    sums = []
    for threads in (1, 2, 3, 7):
        acc = Accumulator.empty(D, 2, threads)
        insert_images(acc, rots, spectra, None)
        sums.append(acc)
    for acc in sums[1:]:
        assert np.array_equal(acc.data, sums[0].data) and np.array_equal(acc.weight, sums[0].weight)


@pytest.mark.parametrize("max_frequency", [0.5, 0.3])
def test_jax_insertion_equals_the_numba_kernel(rng, max_frequency):
    """The XLA insertion (float32 sums, shapes padded to buckets) must give the numba
    kernel's sums, on the whole padded grid and on a cropped one, CTFs and weights included."""
    d, n = 24, 37
    rots = Rotation.random(n, random_state=6).as_matrix()
    spectra = (rng.standard_normal((n, d, d // 2 + 1)) + 1j * rng.standard_normal((n, d, d // 2 + 1)))
    ctf = rng.uniform(-1, 1, (n, d, d // 2 + 1)).astype(np.float32)
    weights = rng.uniform(0.2, 1, n)
    sums = {}
    for kernel in ("numpy", "jax"):
        acc = Accumulator.empty(d, 2, 2, max_frequency)
        insert_images(acc, rots, spectra.astype(np.complex64), ctf, max_frequency, weights, kernel=kernel)
        sums[kernel] = acc
    a, b = sums["numpy"], sums["jax"]
    assert a.data.shape == b.data.shape and np.count_nonzero(a.weight) > 0.2 * a.weight.size
    np.testing.assert_allclose(b.data, a.data, rtol=0, atol=1e-5 * np.abs(a.data).max())
    np.testing.assert_allclose(b.weight, a.weight, rtol=0, atol=1e-5 * a.weight.max())
