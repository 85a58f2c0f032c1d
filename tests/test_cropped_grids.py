"""Work at the resolution in use: the cropped padded transforms equal numpy's full padded
FFTs cropped, and a reconstruction on a cropped grid equals the whole grid's."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from cryoalign.fourier.cropped import central_inverse, cropped_grid_size, padded_spectrum
from cryoalign.fourier.slicing import extract_slices, prepare_transform
from cryoalign.reconstruct.backproject import Accumulator, insert_images, on_grid, reconstruct_map
from cryoalign.validate.fsc import fsc


def full_padded_spectrum(volume, pad):
    """numpy: the whole zero-padded map's centred spectrum (centre voxel at the origin)."""
    d = volume.shape[0]
    dp = pad * d
    padded = np.zeros((dp,) * 3)
    lo = dp // 2 - d // 2
    padded[lo:lo + d, lo:lo + d, lo:lo + d] = volume
    return np.fft.fftshift(np.fft.fftn(np.fft.ifftshift(padded)))


@pytest.mark.parametrize("d, pad, size", [(16, 2, 12), (16, 2, 32), (10, 2, 8), (12, 3, 20)])
def test_padded_spectrum_is_the_full_padded_fft_cropped(rng, d, pad, size):
    volume = rng.standard_normal((d, d, d))
    c = pad * d // 2
    block = slice(c - size // 2, c + size // 2)
    expected = full_padded_spectrum(volume, pad)[block, block, block]
    got = padded_spectrum(volume.astype(np.float32), pad, size)
    assert got.shape == (size,) * 3
    assert np.abs(got - expected).max() < 1e-5 * np.abs(expected).max()


@pytest.mark.parametrize("d, pad, size", [(16, 2, 12), (16, 2, 32), (12, 3, 20)])
def test_central_inverse_is_the_full_padded_irfftn_at_the_box(rng, d, pad, size):
    shape = (size, size, size // 2 + 1)
    half = rng.standard_normal(shape) + 1j * rng.standard_normal(shape)
    dp = pad * d
    c = dp // 2
    grid = np.zeros((dp, dp, dp // 2 + 1), complex)
    grid[c - size // 2:c + size // 2, c - size // 2:c + size // 2, :size // 2 + 1] = half
    full = np.fft.irfftn(np.fft.ifftshift(grid, axes=(0, 1)), s=(dp,) * 3, axes=(0, 1, 2))
    index = (np.arange(d) - d // 2) % dp
    expected = full[np.ix_(index, index, index)]
    got = central_inverse(half, pad, d)
    assert np.abs(got - expected).max() < 1e-5 * np.abs(expected).max()


def test_grid_size_holds_the_frequency_and_its_neighbours():
    assert cropped_grid_size(64, 2, 0.5) == 128
    n = cropped_grid_size(64, 2, 0.1)               # radius 12.8 padded voxels
    assert n % 2 == 0 and n // 2 - 2 >= 12.8 and n < 40
    assert Accumulator.empty(64, 2, 1, 0.1).max_frequency >= 0.1
    assert Accumulator.empty(64, 2, 1).max_frequency == 0.5


def test_cropped_transform_samples_as_the_whole_one_within_its_radius(phantom_48):
    rots = Rotation.random(20, random_state=3).as_matrix()
    whole = extract_slices(prepare_transform(phantom_48, 2), rots, r_max=0.2)
    cropped_transform = prepare_transform(phantom_48, 2, max_frequency=0.2)
    assert cropped_transform.data.shape[0] < 2 * 48
    cropped = extract_slices(cropped_transform, rots, r_max=0.2)
    assert np.abs(cropped - whole).max() < 1e-4 * np.abs(whole).max()


@pytest.mark.parametrize("max_frequency", [0.15, 0.3])
def test_a_cropped_accumulator_reconstructs_what_the_whole_grid_does(phantom_48, max_frequency):
    rots = Rotation.random(300, random_state=1).as_matrix()
    spectra = extract_slices(prepare_transform(phantom_48), rots)
    whole, cropped = Accumulator.empty(48, 2, 2), Accumulator.empty(48, 2, 2, max_frequency)
    assert cropped.data.size < whole.data.size / 3
    for acc in (whole, cropped):
        insert_images(acc, rots, spectra, None, r_max=max_frequency)
    r_max = cropped.max_frequency
    ssnr = np.linspace(50, 1, 25)
    for kwargs in ({}, {"ssnr": ssnr}):
        expected = reconstruct_map(whole, r_max=r_max, **kwargs)
        got = reconstruct_map(cropped, **kwargs)
        assert np.abs(got - expected).max() < 1e-5 * np.abs(expected).max()
    # and it is the map, to the inserted resolution
    curve = fsc(reconstruct_map(cropped), phantom_48, 1.0)
    assert curve.values[1:int(max_frequency * 48)].min() > 0.95


def test_on_grid_keeps_the_sums_and_refuses_a_smaller_grid(rng):
    small = Accumulator.empty(16, 2, 1, 0.15)
    n = small.data.shape[0]
    small.data[:] = rng.standard_normal(small.data.shape)
    small.weight[:] = rng.uniform(size=small.weight.shape)
    grown = on_grid(small, 32)
    assert grown.data.shape == (32, 32, 17)
    lo = 16 - n // 2
    assert np.array_equal(grown.data[lo:lo + n, lo:lo + n, :n // 2 + 1], small.data)
    assert grown.weight.sum() == pytest.approx(small.weight.sum())
    with pytest.raises(ValueError, match="grid size"):
        on_grid(grown, n)


@pytest.mark.parametrize("d, pad, size", [(16, 2, 12), (16, 2, 32), (12, 3, 20)])
def test_half_padded_spectrum_is_the_non_negative_x_of_the_whole(rng, d, pad, size):
    volume = rng.standard_normal((d, d, d)).astype(np.float32)
    c = pad * d // 2
    block = slice(c - size // 2, c + size // 2)
    x = np.arange(c, c + size // 2 + 1) % (pad * d)             # +pad D/2 is -pad D/2: periodic
    expected = full_padded_spectrum(volume, pad)[block, block][:, :, x]
    got = padded_spectrum(volume, pad, size, half=True)
    assert got.shape == (size, size, size // 2 + 1)
    assert np.abs(got - expected).max() < 1e-5 * np.abs(expected).max()
