"""Subtomogram averaging end to end: wedge-aware alignment recovers the true 3D poses."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import assert_unfiltered_halves

from cryoalign.cli.main import main as cli
from cryoalign.fourier.filters import fourier_crop, lowpass
from cryoalign.fourier.frequencies import rfft_frequencies
from cryoalign.io.mrc import write_map
from cryoalign.io.relion import load_fourier_weights, read_particles
from cryoalign.optics.wedge import wedge_mask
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
    assert_unfiltered_halves(out, 160.0)


def test_refine_refuses_subtomograms_and_sta_refuses_images(tomo, tmp_path, capsys):
    assert cli(["refine", "--particles", str(tomo / "tomo" / "particles.star"), "--reference",
                str(tomo / "start.mrc"), "--out", str(tmp_path / "x")]) == 2
    assert "cryoalign sta" in capsys.readouterr().err


def test_tilt_ranges_in_place_of_weight_volumes_give_the_same_search(tomo, tmp_path):
    """The simulator's tomogram table and the rlnCtfImage volumes describe the same wedges,
    so one iteration from either finds the same poses."""
    from cryoalign.io.tomograms import read_tomogram_table
    table = read_tomogram_table(tomo / "tomo" / "tomograms.star")
    assert table == {"tomo1": TiltGeometry(-60.0, 60.0), "tomo2": TiltGeometry(-45.0, 65.0)}
    common = ["--particles", str(tomo / "tomo" / "particles.star"), "--reference",
              str(tomo / "start.mrc"), "--diameter", "160", "--max-iter", "1"]
    assert cli(["sta", *common, "--out", str(tmp_path / "volumes")]) == 0
    assert cli(["sta", *common, "--out", str(tmp_path / "table"), "--tomograms",
                str(tomo / "tomo" / "tomograms.star")]) == 0
    a, b = (read_particles(tmp_path / f / "particles.star") for f in ("volumes", "table"))
    np.testing.assert_allclose(a.euler_deg, b.euler_deg, atol=1e-6)
    np.testing.assert_allclose(a.origins_angstrom, b.origins_angstrom, atol=1e-6)


def test_one_tilt_range_for_all_differs_from_the_two_tomograms(tomo, tmp_path):
    common = ["--particles", str(tomo / "tomo" / "particles.star"), "--reference",
              str(tomo / "start.mrc"), "--diameter", "160", "--max-iter", "1"]
    assert cli(["sta", *common, "--out", str(tmp_path / "one"), "--tilt-range=-60,60"]) == 0
    run = (tmp_path / "one" / "run.json").read_text()
    assert '"min_tilt_deg": -60.0' in run and '"max_tilt_deg": 60.0' in run


@pytest.mark.parametrize("rows, message", [
    ("tomo1 -60 60 0\ntomo2 -45 95 0\n", "row 2"),            # beyond +90°
    ("tomo1 -60 60 0\n", "'tomo2'"),                          # a tomogram the particles name
    ("tomo1 -60 abc 0\ntomo2 -45 65 0\n", "cryoalignTiltMax"),
])
def test_bad_tomogram_tables_are_refused_before_work(tomo, tmp_path, capsys, rows, message):
    table = tmp_path / "tomograms.star"
    table.write_text("data_tomograms\nloop_\n_rlnMicrographName\n_cryoalignTiltMin\n"
                     "_cryoalignTiltMax\n_cryoalignTiltAxisAngle\n" + rows)
    out = tmp_path / "run"
    assert cli(["sta", "--particles", str(tomo / "tomo" / "particles.star"), "--reference",
                str(tomo / "start.mrc"), "--out", str(out), "--tomograms", str(table)]) == 2
    err = capsys.readouterr().err
    assert str(table) in err and message in err
    assert not out.exists()


def _small_abinitio_3d():
    """A short subtomogram ab initio run for the 120 particles here: two starts of three
    iterations at 40 Å, four more to 30 Å (HEALPix order 1 throughout)."""
    from cryoalign.refinement.abinitio import AbinitioConfig
    return AbinitioConfig.for_subtomograms(diameter_angstrom=160, starts=2, start_iterations=3,
                                           iterations=4, batch_size=60, max_batch_size=90, held_out=20,
                                           max_resolution_angstrom=30.0, threads=2, seed=1)


def test_sta_without_a_reference_starts_from_the_subtomograms_alone(tomo, tmp_path):
    """The average of randomly rotated subtomograms, searched with their wedges, gives a map
    like the truth after the best rotation and hand (OUT/abinitio/initial_model.mrc); `sta`
    without a reference refines from it to the true poses (up to one global rotation and
    the hand), as from the 36 Å truth."""
    import json

    import cryoalign
    from cryoalign.io.mrc import read_map
    from cryoalign.refinement.abinitio import AbinitioConfig
    from cryoalign.runs.evaluation import aligned_to
    from cryoalign.validate.fsc import fsc
    particles = read_particles(tomo / "tomo" / "particles.star")
    truth, pixel = read_map(tomo / "truth.mrc")
    small = _small_abinitio_3d()
    with pytest.MonkeyPatch.context() as m:
        m.setattr(AbinitioConfig, "for_subtomograms", classmethod(lambda cls, **changes: small))
        result = cryoalign.sta(particles, None, tmp_path / "sta", diameter_angstrom=160, max_iter=3,
                               threads=2)
    model, voxel = read_map(tmp_path / "sta" / "abinitio" / "initial_model.mrc")
    assert voxel == pytest.approx(pixel)
    metrics = json.loads((tmp_path / "sta" / "abinitio" / "metrics.json").read_text())
    assert metrics["signal"]["structure_found"]
    resolution = fsc(aligned_to(model, truth, pixel), truth, pixel).resolution_angstrom(0.5)
    assert resolution < 36.0, resolution             # the blob it starts from: > 60 Å
    summary = evaluate_poses(result.particles, particles, allow_flip=True).summary()
    assert summary["median_angular_error_deg"] < 4.0, summary


def test_subtomogram_ab_initio_refuses_too_few_particles_for_its_defaults(tomo, tmp_path, capsys):
    out = tmp_path / "abinitio"
    assert cli(["abinitio", "--particles", str(tomo / "tomo" / "particles.star"), "--out", str(out),
                "--tilt-range=-60,60"]) == 2
    assert "held_out + batch_size = 150" in capsys.readouterr().err


def test_subtomogram_ab_initio_on_pure_noise_finds_no_structure(tomo):
    """Noise volumes with the particles' wedges: the map ab initio makes from them explains
    held-out noise no better than fresh noise, so `sta` without a reference would refuse."""
    from cryoalign.refinement.abinitio import SignalTest, run_abinitio, signal_test
    from cryoalign.refinement.config import RefineConfig
    from cryoalign.runs.inputs import particle_data
    particles = read_particles(tomo / "tomo" / "particles.star")
    noise = np.random.default_rng(3).standard_normal((len(particles), 32, 32, 32)).astype(np.float32)
    data = particle_data(particles, RefineConfig.for_subtomograms(diameter_angstrom=160), images=noise)
    small = _small_abinitio_3d()
    state = run_abinitio(data, small)
    test = signal_test(data, state.volume, small, state.history[-1].resolution_angstrom)
    assert not test.structure_found and abs(test.z) < SignalTest.THRESHOLD, test
