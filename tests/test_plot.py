"""cryoalign.plot: the public plot helpers return figures of the right data."""

from __future__ import annotations

import numpy as np
from matplotlib.figure import Figure

from cryoalign import plot
from cryoalign.geometry.rotations import euler_to_matrix


def test_public_face_reexports_without_copies():
    from cryoalign.plotting import fsc, gallery, maps, refine
    assert plot.fsc_figure is fsc.fsc_figure and plot.image_gallery is gallery.image_gallery
    assert plot.angular_distribution_figure is refine.angular_distribution_figure
    assert plot.map_slices_figure is maps.map_slices_figure
    assert all(callable(getattr(plot, name)) for name in plot.__all__)


def test_central_slices_of_the_phantom_are_numpy_slices(cftr_map):
    volume, _ = cftr_map
    fig = plot.map_slices_figure(volume)
    images = [ax.images[0].get_array() for ax in fig.axes if ax.images]
    c = volume.shape[0] // 2
    for shown, expected in zip(images, (volume[c], volume[:, c], volume[:, :, c])):
        np.testing.assert_array_equal(np.asarray(shown), expected)
    assert len(images) == 3


def test_projection_along_z_is_the_sum_over_z(cftr_map):
    volume, _ = cftr_map
    fig = plot.projections_figure(volume, [[0, 0, 0]])
    shown = np.asarray(fig.axes[0].images[0].get_array())
    expected = volume.sum(axis=0)
    assert np.corrcoef(shown.ravel(), expected.ravel())[0, 1] > 0.99


def test_power_spectrum_matches_a_direct_shell_mean(cftr_map):
    volume, pixel = cftr_map
    p = plot.power_spectrum(volume)
    d = volume.shape[0]
    assert p.shape == (d // 2 + 1,)
    f = np.fft.fftshift(np.fft.fftn(volume.astype(np.float64)))
    k = np.arange(d) - d // 2
    r = np.rint(np.sqrt(k[:, None, None] ** 2 + k[None, :, None] ** 2 + k[None, None, :] ** 2))
    for shell in (0, 3, 10, 31):
        np.testing.assert_allclose(p[shell], np.mean(np.abs(f[r == shell]) ** 2), rtol=1e-6)
    from cryoalign.fourier.filters import lowpass
    low = plot.power_spectrum(lowpass(volume, 15.0, pixel))
    cut = int(d * pixel / 15.0) + 3          # past the raised-cosine edge (2 shells)
    assert np.all(low[cut:] < 1e-6 * p[cut:].max())
    assert isinstance(plot.power_spectrum_figure({"map": volume}, pixel), Figure)


def test_fourier_coverage_counts_central_sections():
    d = 16
    one = plot.fourier_coverage(np.eye(3)[None], d)
    assert one.shape == (d, d, d // 2 + 1)
    c = d // 2
    # the identity's central section is the k_z = 0 plane (within the Nyquist disc)
    inside = one[c] > 0
    assert inside[c, : d // 2].all() and one[c + 3].max() == 0 and one[c - 3].max() == 0
    two = plot.fourier_coverage(np.stack([np.eye(3)] * 2), d)
    np.testing.assert_allclose(two, 2 * one)
    # a view along x fills the k_x = 0 plane instead
    along_x = euler_to_matrix(np.array([[0.0, 90.0, 0.0]]))
    w = plot.fourier_coverage(along_x, d)
    assert w[:, :, 0].sum() > 0.9 * w.sum()


def test_orientation_sphere_and_fsc_figures(cftr_map):
    volume, pixel = cftr_map
    rotations = euler_to_matrix(np.array([[0.0, 0.0, 0.0], [90.0, 90.0, 0.0]]))
    views = plot.viewing_directions(rotations)
    np.testing.assert_allclose(views, [[0, 0, 1], [0, 1, 0]], atol=1e-12)
    assert isinstance(plot.orientation_sphere_figure(rotations), Figure)
    fig = plot.map_fsc_figure(volume, volume, pixel)
    line = fig.axes[0].lines[0]
    np.testing.assert_allclose(line.get_ydata(), 1.0, atol=1e-9)
