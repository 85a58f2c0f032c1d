"""Simulated mixtures: states and junk shuffled into one stack, the truth beside it, the
picks without it, one noise sigma set by the good particles."""

from __future__ import annotations

import json

import mrcfile
import numpy as np
import pytest
from conftest import blob_phantom

from cryoalign.cli.main import main as cli
from cryoalign.errors import InputError
from cryoalign.fourier.slicing import project
from cryoalign.geometry.rotations import euler_to_matrix
from cryoalign.io.mrc import write_map
from cryoalign.io.relion import read_particles
from cryoalign.runs.mixture_dataset import write_mixture_dataset
from cryoalign.simulate.mixture import JUNK_KIND, TRUE_STATE, MixtureConfig
from cryoalign.simulate.particles2d import SIMULATION_PAD, SPAConfig

D, PIXEL = 32, 4.0
MIXTURE = MixtureConfig((30, 20), junk_noise=7, junk_protein=5)


@pytest.fixture(scope="module")
def states():
    return [blob_phantom(D, seed=1).astype(np.float32), blob_phantom(D, seed=2).astype(np.float32)]


def _simulate(out, states, snr, **spa):
    config = SPAConfig(n_particles=MIXTURE.total, snr=snr, seed=4, **spa)
    return write_mixture_dataset(out, states, PIXEL, MIXTURE, config)


def test_truth_columns_picks_and_noise_free_images(tmp_path, states):
    record = _simulate(tmp_path, states, None, apply_ctf=False, max_shift_px=0.0)
    truth = read_particles(tmp_path / "particles.star")
    state, kind = truth.extra[TRUE_STATE].astype(int), truth.extra[JUNK_KIND].astype(str)
    assert [int(np.sum(state == s)) for s in (1, 2)] == [30, 20] and np.sum(state == 0) == 12
    assert np.sum(kind == "noise") == 7 and np.sum(kind == "protein") == 5
    assert np.all((kind == "none") == (state > 0))
    assert np.any(np.diff(state) != 0) and not np.all(np.diff(state) >= 0)      # shuffled
    picked = read_particles(tmp_path / "picked.star")
    assert TRUE_STATE not in picked.extra and JUNK_KIND not in picked.extra
    assert np.all(picked.euler_deg == 0) and np.all(picked.origins_angstrom == 0)
    assert picked.image_names == truth.image_names
    np.testing.assert_array_equal(picked.ctf.defocus_u_angstrom, truth.ctf.defocus_u_angstrom)
    stack = mrcfile.read(tmp_path / "particles.mrcs")
    junk = mrcfile.read(tmp_path / "junk_protein.mrc")
    maps = [mrcfile.read(tmp_path / name) for name in record["truth_maps"]]
    np.testing.assert_array_equal(maps[1], states[1])
    rotations = euler_to_matrix(truth.euler_deg)
    # each image is the projection of its own map at its own pose (the full-grid projector)
    for i in range(len(truth)):
        if kind[i] == "noise":
            assert np.all(stack[i] == 0)
            continue
        volume = junk if kind[i] == "protein" else maps[state[i] - 1]
        expected = project(volume, rotations[i:i + 1], pad=SIMULATION_PAD)[0]
        np.testing.assert_allclose(stack[i], expected, atol=0.02 * np.abs(expected).max())
    # the default junk protein is smaller than the states
    assert 0 < junk.sum() < 0.5 * min(m.sum() for m in maps)


def test_one_noise_sigma_from_the_good_particles(tmp_path, states):
    clean_record = _simulate(tmp_path / "clean", states, None)
    noisy_record = _simulate(tmp_path / "noisy", states, 0.05)
    clean = mrcfile.read(tmp_path / "clean" / "particles.mrcs").astype(np.float64)
    noisy = mrcfile.read(tmp_path / "noisy" / "particles.mrcs").astype(np.float64)
    kind = read_particles(tmp_path / "noisy" / "particles.star").extra[JUNK_KIND].astype(str)
    good = kind == "none"
    # the same seed draws the same poses, shuffle and junk before the noise
    np.testing.assert_array_equal(mrcfile.read(tmp_path / "clean" / "junk_protein.mrc"),
                                  mrcfile.read(tmp_path / "noisy" / "junk_protein.mrc"))
    sigma = np.sqrt(clean[good].var(axis=(1, 2)).mean() / 0.05)
    assert noisy_record["noise_sigma"] == pytest.approx(sigma, rel=1e-5)
    assert clean_record["noise_sigma"] == 0
    residual = (noisy - clean).std(axis=(1, 2))            # every kind of image: the same noise
    for k in ("none", "noise", "protein"):
        assert residual[kind == k].mean() == pytest.approx(sigma, rel=0.03)
    record = json.loads((tmp_path / "noisy" / "simulation.json").read_text())
    assert record["seed"] == 4 and record["state_counts"] == [30, 20]
    assert "good particles" in record["snr_definition"]


def test_mixture_config_and_map_checks(tmp_path, states):
    with pytest.raises(InputError, match="expected some good particles"):
        MixtureConfig((0, 0), junk_noise=3)
    with pytest.raises(InputError, match="one count >= 0 per state"):
        MixtureConfig((3, -1))
    with pytest.raises(InputError, match="expected the even cubic box of the first state"):
        write_mixture_dataset(tmp_path, [states[0], states[1][:30, :30, :30]], PIXEL,
                              MixtureConfig((2, 2)), SPAConfig(n_particles=4))


def test_cli_simulate_mixture(tmp_path, states):
    for k, volume in enumerate(states):
        write_map(tmp_path / f"s{k}.mrc", volume, PIXEL)
    write_map(tmp_path / "junk.mrc", 0.2 * states[0], PIXEL)
    argv = ["simulate", "mixture", "--map", str(tmp_path / "s0.mrc"), "--map", str(tmp_path / "s1.mrc"),
            "--n", "6", "4", "--junk-noise", "2", "--junk-protein", "3", "--junk-map",
            str(tmp_path / "junk.mrc"), "--snr", "0.1", "--out", str(tmp_path / "mix"), "--seed", "9"]
    assert cli(argv) == 0
    record = json.loads((tmp_path / "mix" / "simulation.json").read_text())
    assert record["n_particles"] == 15 and record["seed"] == 9 and record["snr"] == 0.1
    np.testing.assert_array_equal(mrcfile.read(tmp_path / "mix" / "junk_protein.mrc"), 0.2 * states[0])
    assert cli(argv) == 2                                               # the folder holds a dataset
    assert cli(argv[:6] + ["--n", "6", "--out", str(tmp_path / "other")]) == 2    # one count, two maps
