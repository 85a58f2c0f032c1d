"""Subtomogram averaging end to end: wedge-aware alignment recovers the true 3D poses."""

from __future__ import annotations

import numpy as np
import pytest

from cryoalign.cli.main import main as cli
from cryoalign.fourier.filters import fourier_crop, lowpass
from cryoalign.io.mrc import write_map
from cryoalign.io.relion import load_fourier_weights, read_particles
from cryoalign.optics.wedge import wedge_mask
from cryoalign.fourier.frequencies import rfft_frequencies
from cryoalign.types import TiltGeometry
from cryoalign.validate.poses import evaluate_poses


@pytest.fixture(scope="module")
def tomo(tmp_path_factory, cftr_map):
    volume, pixel = cftr_map
    small = fourier_crop(volume, 32)
    folder = tmp_path_factory.mktemp("sta")
    write_map(folder / "truth.mrc", small, 2 * pixel)
    write_map(folder / "start.mrc", lowpass(small, 36.0, 2 * pixel), 2 * pixel)
    assert cli(["simulate", "subtomo", "--map", str(folder / "truth.mrc"), "--out",
                str(folder / "tomo"), "--n", "120", "--snr", "0.3", "--tilt-range=-60,60",
                "--tilt-range=-45,65", "--max-shift-px", "1.5", "--seed", "5"]) == 0
    return folder


def test_weights_read_back_on_the_rfft_grid(tomo):
    p = read_particles(tomo / "tomo" / "particles.star")
    w = load_fourier_weights(p, np.array([0, 1]))
    freqs = rfft_frequencies((32, 32, 32))
    expected = wedge_mask(freqs, TiltGeometry(-60.0, 60.0))
    below = np.all([np.abs(k) < 0.5 for k in freqs], axis=0)       # Nyquist planes differ by sign
    np.testing.assert_array_equal(w[0][below], expected[below])
    assert not np.array_equal(w[0], w[1])                            # the other tomogram's wedge


def test_wedge_aware_sta_recovers_poses(tomo, tmp_path):
    out = tmp_path / "sta"
    assert cli(["sta", "--particles", str(tomo / "tomo" / "particles.star"), "--reference",
                str(tomo / "start.mrc"), "--out", str(out), "--diameter", "160",
                "--max-iter", "3", "--threads", "2"]) == 0
    truth = read_particles(tomo / "tomo" / "particles.star")
    refined = read_particles(out / "particles.star")
    assert refined.origins_angstrom.shape == (120, 3)
    summary = evaluate_poses(refined, truth).summary()
    assert summary["median_angular_error_deg"] < 4.0
    assert summary["median_shift_error_angstrom"] < 6.0                 # one 6-Å voxel


def test_refine_refuses_subtomograms_and_sta_refuses_images(tomo, tmp_path, capsys):
    assert cli(["refine", "--particles", str(tomo / "tomo" / "particles.star"), "--reference",
                str(tomo / "start.mrc"), "--out", str(tmp_path / "x")]) == 2
    assert "cryoalign sta" in capsys.readouterr().err
