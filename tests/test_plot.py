"""cryoalign.plotting: the public plot helpers return figures of the right data, and the
numerics they draw (power spectrum, viewing directions, Fourier coverage) agree with
independent computations."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
from matplotlib.figure import Figure
from matplotlib.image import imread
from scipy.spatial.transform import Rotation

from cryoalign import plotting
from cryoalign.fourier.spectra import power_spectrum
from cryoalign.geometry.directions import viewing_directions
from cryoalign.geometry.rotations import euler_to_matrix
from cryoalign.plotting.evaluation import ERROR_CLIP_DEG
from cryoalign.reconstruct.pose_coverage import fourier_coverage


def test_public_face_reexports_without_copies():
    from cryoalign.plotting import evaluation, fsc, gallery, maps, refine, sweep
    assert plotting.fsc_figure is fsc.fsc_figure and plotting.image_gallery is gallery.image_gallery
    assert plotting.angular_distribution_figure is refine.angular_distribution_figure
    assert plotting.map_slices_figure is maps.map_slices_figure
    assert plotting.central_slices_png is maps.central_slices_png
    assert plotting.angular_error_figure is evaluation.angular_error_figure
    assert plotting.sweep_figure is sweep.sweep_figure
    assert all(callable(getattr(plotting, name)) for name in plotting.__all__)


def test_importing_plotting_loads_no_pyplot_and_sets_no_backend():
    code = ("import sys, matplotlib, cryoalign.plotting; "
            "assert 'matplotlib.pyplot' not in sys.modules; "
            "assert matplotlib.rcParams._get_backend_or_none() is None")
    subprocess.run([sys.executable, "-c", code], check=True)


def test_central_slices_of_the_phantom_are_numpy_slices(cftr_map):
    volume, _ = cftr_map
    fig = plotting.map_slices_figure(volume)
    images = [ax.images[0].get_array() for ax in fig.axes if ax.images]
    c = volume.shape[0] // 2
    for shown, expected in zip(images, (volume[c], volume[:, c], volume[:, :, c])):
        np.testing.assert_array_equal(np.asarray(shown), expected)
    assert len(images) == 3


def test_central_slices_png_writes_one_decodable_image(cftr_map, tmp_path):
    volume, _ = cftr_map
    path = tmp_path / "slices.png"
    plotting.central_slices_png(volume, path, "phantom")
    img = imread(path)
    assert img.ndim == 3 and img.shape[1] > 600 and img[..., :3].std() > 0.01
    assert [p.name for p in tmp_path.iterdir()] == ["slices.png"]      # no temporary left


def test_projection_along_z_is_the_sum_over_z(cftr_map):
    volume, _ = cftr_map
    fig = plotting.projections_figure(volume, [[0, 0, 0]])
    shown = np.asarray(fig.axes[0].images[0].get_array())
    expected = volume.sum(axis=0)
    assert np.corrcoef(shown.ravel(), expected.ravel())[0, 1] > 0.99


def direct_shell_power(x: np.ndarray) -> np.ndarray:
    """Mean ``|F|^2`` of the full (not half) centred FFT over rounded radii ``0 .. D//2``."""
    d = x.shape[0]
    f = np.fft.fftshift(np.fft.fftn(np.fft.ifftshift(x.astype(np.float64))))
    k = np.arange(d) - d // 2
    r = np.rint(np.sqrt(sum(np.meshgrid(*[k ** 2] * x.ndim, indexing="ij"))))
    return np.array([np.mean(np.abs(f[r == s]) ** 2) for s in range(d // 2 + 1)])


def test_power_spectrum_matches_a_direct_shell_mean(cftr_map):
    volume, pixel = cftr_map
    p = power_spectrum(volume)
    d = volume.shape[0]
    assert p.shape == (d // 2 + 1,)
    np.testing.assert_allclose(p, direct_shell_power(volume), rtol=1e-6)
    image = volume.sum(axis=0)
    np.testing.assert_allclose(power_spectrum(image), direct_shell_power(image), rtol=1e-6)
    from cryoalign.fourier.filters import lowpass
    low = power_spectrum(lowpass(volume, 15.0, pixel))
    cut = int(d * pixel / 15.0) + 3          # past the raised-cosine edge (2 shells)
    assert np.all(low[cut:] < 1e-6 * p[cut:].max())
    fig = plotting.power_spectrum_figure({"map": volume}, pixel)
    np.testing.assert_allclose(fig.axes[0].lines[0].get_ydata(), p[1:])


def test_fourier_coverage_counts_central_sections():
    d = 16
    one = fourier_coverage(np.eye(3)[None], d)
    assert one.shape == (d, d, d // 2 + 1)
    c = d // 2
    # the identity's central section is the k_z = 0 plane (within the Nyquist disc)
    inside = one[c] > 0
    assert inside[c, : d // 2].all() and one[c + 3].max() == 0 and one[c - 3].max() == 0
    two = fourier_coverage(np.stack([np.eye(3)] * 2), d)
    np.testing.assert_allclose(two, 2 * one)
    # a view along x fills the k_x = 0 plane instead
    along_x = euler_to_matrix(np.array([[0.0, 90.0, 0.0]]))
    w = fourier_coverage(along_x, d)
    assert w[:, :, 0].sum() > 0.9 * w.sum()


def test_viewing_directions_are_the_beam_axis_in_map_coordinates():
    rng = np.random.default_rng(3)
    euler = np.column_stack([rng.uniform(-180, 180, 50), rng.uniform(0, 180, 50),
                             rng.uniform(-180, 180, 50)])
    rotations = euler_to_matrix(euler)          # map -> particle, so the beam is A^T z
    expected = Rotation.from_matrix(rotations).inv().apply([0.0, 0.0, 1.0])
    np.testing.assert_allclose(viewing_directions(rotations), expected, atol=1e-12)
    simple = euler_to_matrix(np.array([[0.0, 0.0, 0.0], [90.0, 90.0, 0.0]]))
    np.testing.assert_allclose(viewing_directions(simple), [[0, 0, 1], [0, 1, 0]], atol=1e-12)


def test_orientation_sphere_and_fsc_figures(cftr_map):
    volume, pixel = cftr_map
    rotations = euler_to_matrix(np.array([[0.0, 0.0, 0.0], [90.0, 90.0, 0.0]]))
    assert isinstance(plotting.orientation_sphere_figure(rotations), Figure)
    assert isinstance(plotting.angular_distribution_figure(rotations), Figure)
    fig = plotting.map_fsc_figure(volume, volume, pixel)
    line = fig.axes[0].lines[0]
    np.testing.assert_allclose(line.get_ydata(), 1.0, atol=1e-9)


def test_angular_error_figure_is_a_histogram_of_the_clipped_errors():
    errors = np.random.default_rng(1).gamma(2.0, 3.0, 500)
    errors[:5] = [0.0, 19.99, 20.0, 35.0, 170.0]
    fig = plotting.angular_error_figure(errors, float(np.median(errors)))
    assert isinstance(fig, Figure) and len(fig.axes) == 1
    ax = fig.axes[0]
    counts, edges = np.histogram(np.clip(errors, 0, ERROR_CLIP_DEG), bins=80, range=(0, ERROR_CLIP_DEG))
    np.testing.assert_array_equal([bar.get_height() for bar in ax.patches], counts)
    np.testing.assert_allclose([bar.get_x() for bar in ax.patches], edges[:-1])
    assert counts.sum() == len(errors) and counts[-1] >= 3
    (median,) = ax.lines
    np.testing.assert_allclose(median.get_xdata(), np.median(errors))


def test_sweep_figure_draws_each_metric_against_the_swept_value():
    records = [{"simulate.snr": snr, "refine.search": search, "median_angular_error_deg": err,
                "fsc_truth_0.5_angstrom": 2 * err, "refine_seconds": 1.0}
               for search, scale in (("global", 1.0), ("local", 2.0))
               for snr, err in ((1.0, scale), (0.1, 3 * scale), (0.5, 2 * scale))]
    fig = plotting.sweep_figure(records, "simulate.snr", ["refine.search"])
    assert len(fig.axes) == 3 and all(ax.get_xscale() == "log" for ax in fig.axes)
    first = fig.axes[0]
    assert [line.get_label() for line in first.lines] == ["search global", "search local"]
    np.testing.assert_allclose(first.lines[0].get_xdata(), [0.1, 0.5, 1.0])
    np.testing.assert_allclose(first.lines[1].get_ydata(), [6.0, 4.0, 2.0])
    np.testing.assert_allclose(fig.axes[1].lines[0].get_ydata(), [6.0, 4.0, 2.0])
