"""The half sets joined below a resolution (cryoalign.reconstruct.halves) and, through the
M-step, still independent above it."""

from __future__ import annotations

import numpy as np

from cryoalign.reconstruct.backproject import Accumulator
from cryoalign.reconstruct.halves import join_radius_shells, joined_at_low_resolution


def _random_accumulator(rng, d: int, pad: int) -> Accumulator:
    n = pad * d
    shape = (n, n, n // 2 + 1)
    return Accumulator(rng.standard_normal(shape) + 1j * rng.standard_normal(shape),
                       rng.uniform(0.5, 2.0, shape), d, pad)


def test_joined_halves_share_the_mean_inside_the_radius_and_keep_their_own_outside(rng):
    d, pad, radius = 16, 2, 3.4
    a, b = _random_accumulator(rng, d, pad), _random_accumulator(rng, d, pad)
    ja, jb = joined_at_low_resolution(a, b, radius)
    n = pad * d
    # the unpadded shell of every padded-grid voxel, computed here from its indices
    k = np.arange(n) - n // 2
    kz, ky, kx = np.meshgrid(k, k, np.arange(n // 2 + 1), indexing="ij")
    inside = np.rint(np.sqrt(kx ** 2 + ky ** 2 + kz ** 2) / pad) <= radius
    assert 0 < inside.sum() < inside.size
    for joined, own in ((ja, a), (jb, b)):
        np.testing.assert_allclose(joined.data[inside], 0.5 * (a.data + b.data)[inside])
        np.testing.assert_allclose(joined.weight[inside], 0.5 * (a.weight + b.weight)[inside])
        np.testing.assert_array_equal(joined.data[~inside], own.data[~inside])
        np.testing.assert_array_equal(joined.weight[~inside], own.weight[~inside])
    assert joined_at_low_resolution(a, b, 0.5) == (a, b)          # below one shell: nothing joined
    assert join_radius_shells(64, 3.0, 40.0) == 64 * 3.0 / 40.0
    assert join_radius_shells(64, 3.0, 0.0) == 0.0


def _phase_randomised(images: np.ndarray, beyond_shell: float, rng) -> np.ndarray:
    """Each image with the phases of its Fourier coefficients beyond ``beyond_shell`` drawn at
    random (amplitudes kept): no two images share anything there."""
    d = images.shape[-1]
    spectra = np.fft.rfft2(images)
    ky = np.fft.fftfreq(d) * d
    kx = np.arange(d // 2 + 1)
    far = np.sqrt(ky[:, None] ** 2 + kx[None, :] ** 2) > beyond_shell
    phases = np.exp(2j * np.pi * rng.uniform(size=spectra.shape))
    spectra = np.where(far, np.abs(spectra) * phases, spectra)
    return np.fft.irfft2(spectra, s=(d, d)).astype(np.float32)


def test_the_half_fsc_beyond_the_join_comes_from_independent_halves(small_spa_dataset, rng):
    """Images whose phases are random beyond 24 Å, at their true poses, reconstructed with the
    halves joined below 40 Å: the half-map FSC and the FSC of the next half references both
    fall below 0.143 beyond the randomised shell (nothing joined leaks there), while the two
    references' accumulators are one below the join. (The filtered references themselves are
    near zero beyond, where the mask's spread of their shared low shells dominates.)"""
    from cryoalign.geometry.rotations import euler_to_matrix
    from cryoalign.io.relion import load_particle_images, read_particles
    from cryoalign.reconstruct.backproject import reconstruct_map
    from cryoalign.refinement.backend import SerialBackend
    from cryoalign.refinement.config import RefineConfig
    from cryoalign.refinement.iteration import EStepResult, m_step
    from cryoalign.runs.inputs import particle_data
    from cryoalign.validate.fsc import fsc
    folder = small_spa_dataset(n=400, snr=None, seed=5, max_shift_px=0.0)
    particles = read_particles(folder / "sim" / "particles.star")
    d, pixel = particles.box_size, particles.pixel_size_angstrom          # 32 px, 6 Å/px
    beyond = d * pixel / 24.0                                             # shell 8
    images = _phase_randomised(load_particle_images(particles, np.arange(len(particles))), beyond, rng)
    config = RefineConfig(diameter_angstrom=170, low_resolution_join_angstrom=40.0, dynamic_mask=False)
    data = particle_data(particles, config, images=images)
    n = len(particles)
    subsets = np.where(np.arange(n) % 2 == 0, 1, 2)
    found = EStepResult(euler_to_matrix(particles.euler_deg), particles.origins_angstrom / pixel, np.zeros(n),
                        {1: None, 2: None}, (1.0, 1.0), 0.0, 0.0)
    built = m_step(data, data, subsets, found, config, SerialBackend())
    far = slice(int(beyond) + 2, d // 2)
    assert np.all(built.half_fsc.values[far] < 0.143), built.half_fsc.values
    assert np.all(built.half_fsc.values[1:4] > 0.9)                        # the signal below is real
    joined_maps = [reconstruct_map(h) for h in built.halves]
    assert np.all(fsc(joined_maps[0], joined_maps[1], pixel).values[far] < 0.143)
    join = join_radius_shells(d, pixel, 40.0)
    a, b = built.halves
    size = a.data.shape[0]
    k = np.arange(size) - size // 2
    kz, ky, kx = np.meshgrid(k, k, np.arange(size // 2 + 1), indexing="ij")
    inside = np.rint(np.sqrt(kx ** 2 + ky ** 2 + kz ** 2) / a.pad) <= join
    np.testing.assert_array_equal(a.data[inside], b.data[inside])
    assert not np.allclose(a.data[~inside], b.data[~inside])
