"""K-class ab initio (``cryoalign abinitio --k K``): classes from the particles alone, junk
labelled on held-out particles."""

from __future__ import annotations

import json

import numpy as np
import pytest

from cryoalign.errors import InputError
from cryoalign.io.mrc import read_map
from cryoalign.io.relion import read_particles
from cryoalign.refinement.abinitio import AbinitioConfig
from cryoalign.refinement.abinitio_classes import (
    ClassAbinitioConfig,
    ClassAbinitioState,
    class_abinitio_step,
    class_evidence,
    initial_class_abinitio_state,
    run_class_abinitio,
)
from cryoalign.refinement.classes import class_posteriors
from cryoalign.refinement.config import RefineConfig
from cryoalign.refinement.noise_model import mean_power_whitening
from cryoalign.runs.class_truth import fsc_to_truth
from cryoalign.runs.inputs import particle_data


@pytest.fixture(scope="module")
def junk_mixture(tmp_path_factory):
    """300 CFTR particles at 64 px (the shipped phantom, 3 Å/px), SNR 0.1, with 60 noise
    boxes and 60 images of NBD1 alone at the same noise level, from ``write_mixture_dataset``."""
    from cryoalign.density.phantom import JUNK_PROTEIN_FILE, load_phantom
    from cryoalign.runs.mixture_dataset import write_mixture_dataset
    from cryoalign.simulate.mixture import MixtureConfig
    from cryoalign.simulate.particles2d import SPAConfig
    volume, pixel = load_phantom()
    folder = tmp_path_factory.mktemp("junk_mixture")
    mixture = MixtureConfig((300,), junk_noise=60, junk_protein=60)
    write_mixture_dataset(folder, [volume], pixel, mixture,
                          SPAConfig(n_particles=mixture.total, snr=0.1, seed=5),
                          load_phantom(JUNK_PROTEIN_FILE)[0])
    return folder, volume, pixel


def test_the_evidence_fits_one_amplitude_per_class():
    """Two classes whose particles' cross terms are the energies times 1 (class 1's) or 0.5
    (class 2's): each particle's evidence prefers its own class, and a particle that fits
    nothing (cross 0) prefers the class of the smaller amplitude, which predicts less."""
    energy = np.full((6, 2), 10.0)
    cross = np.array([[10.0, 5.0]] * 3 + [[5.0, 2.5]] * 2 + [[0.0, 0.0]])
    cross[3:5, 1] = 5.0                    # class 2's members fit it at amplitude 0.5
    cross[3:5, 0] = 1.0
    evidence = class_evidence(cross, energy, 1.0, np.array([0.5, 0.5]))
    best = np.argmax(class_posteriors(evidence, np.array([0.5, 0.5])), axis=1)
    np.testing.assert_array_equal(best, [0, 0, 0, 1, 1, 1])


def test_a_particle_in_the_junk_class_that_passes_the_junk_test_goes_to_a_structure_class():
    """Class 1 holds structure, class 2 is labelled junk (z 0 on its members). Noise boxes
    score 0 +- 1 in class 1: a particle of the junk class scoring 10 there (z 10, above
    max(3, half the median z)) is rescued into class 1; one scoring 0.5 stays junk; one in
    class 1 scoring 0.5 is not junk (the test only judges the junk class's members)."""
    from cryoalign.refinement.abinitio import SignalTest
    from cryoalign.refinement.abinitio_classes import ClassAssignment, ClassScores, particle_classes
    n = 6
    posteriors = np.array([[0.9, 0.1], [0.9, 0.1], [0.9, 0.1], [0.2, 0.8], [0.3, 0.7], [0.9, 0.1]])
    best = np.array([[10.0, 1.0], [9.0, 1.0], [11.0, 1.0], [10.0, 9.0], [0.5, 0.4], [0.5, 0.2]])
    assigned = ClassAssignment(posteriors, np.tile(np.eye(3), (n, 2, 1, 1)), np.zeros((n, 2, 2)), best,
                               np.ones((n, 2)))
    noise = np.stack([np.linspace(-1.7, 1.7, 50), np.zeros(50)], axis=1)
    scores = ClassScores(np.array([0.6, 0.4]), (SignalTest(10.0, 0.0, 20.0), SignalTest(0.0, 0.0, 0.0)),
                         np.array([30, 20]), noise)
    np.testing.assert_array_equal(scores.junk, [False, True])
    final = particle_classes(assigned, scores)
    np.testing.assert_array_equal(final.best_class, [0, 0, 0, 0, 1, 0])
    np.testing.assert_array_equal(final.junk, [False, False, False, False, True, False])
    z = (best[:, 0] - noise[:, 0].mean()) / noise[:, 0].std()
    np.testing.assert_allclose(final.junk_z, z)


def test_command_line_labels_the_junk_class_and_writes_the_run(junk_mixture, tmp_path):
    """`abinitio --k 2` on 300 CFTR images + 60 noise boxes + 60 NBD1 images: >= 90% of each
    kind of junk flagged, <= 5% of the good particles, the other
    class labelled structure and its map within 30 Å (FSC 0.5) of the truth after the best
    rotation and hand; the run folder holds the class maps, a particles STAR with the class
    columns, metrics with the held-out scores, the figures and the report."""
    from cryoalign.cli.main import main
    folder, truth, pixel = junk_mixture
    out = tmp_path / "abk"
    assert main(["abinitio", "--particles", str(folder / "picked.star"), "--out", str(out), "--k", "2",
                 "--diameter", "160", "--seed", "5", "--threads", "2",
                 "--max-resolution", "18", "--iterations", "10"]) == 0
    for name in ("class_001.mrc", "class_002.mrc", "particles.star", "metrics.json", "class_slices.png",
                 "class_sizes.png", "report.html", "run.json"):
        assert (out / name).is_file(), name
    classes = json.loads((out / "metrics.json").read_text())["classes"]
    assert sorted(c["junk"] for c in classes) == [False, True]
    good_class = next(c["class"] for c in classes if not c["junk"])
    result = read_particles(out / "particles.star")
    kind = read_particles(folder / "particles.star").extra["rlnCryoalignJunkKind"].astype(str)
    junk = result.extra["rlnCryoalignJunk"].astype(bool)
    assert np.all(result.extra["rlnClassNumber"][~junk] == good_class)
    probabilities = np.stack([result.extra[f"rlnCryoalignClassProbability{c:03d}"] for c in (1, 2)], axis=1)
    np.testing.assert_allclose(probabilities.sum(axis=1), 1.0, atol=1e-6)
    for name in ("noise", "protein"):
        assert junk[kind == name].mean() >= 0.9, name
    assert junk[kind == "none"].mean() <= 0.05
    assert fsc_to_truth(read_map(out / f"class_{good_class:03d}.mrc")[0], truth, pixel) <= 30.0
    assert "JUNK" in (out / "report.html").read_text()


def test_a_continued_run_repeats_the_uninterrupted_one(junk_mixture):
    """Two iterations, then two more from the saved state, equal four in a row; options
    out of range are refused."""
    folder, _, _ = junk_mixture
    parts = read_particles(folder / "picked.star")
    data = particle_data(parts, RefineConfig(diameter_angstrom=160))
    config = ClassAbinitioConfig(k=2, abinitio=AbinitioConfig(diameter_angstrom=160, start_iterations=2,
                                                              iterations=2, batch_size=60, max_batch_size=80,
                                                              held_out=20, candidates=3, seed=2))
    whole = run_class_abinitio(data, config)
    inv_sigma2 = mean_power_whitening(data, config.abinitio.chunk_size)
    state = initial_class_abinitio_state(data, config)
    for _ in range(2):
        state = class_abinitio_step(state, data, config, inv_sigma2)
    state = ClassAbinitioState.from_arrays(state.to_arrays())
    resumed = run_class_abinitio(data, config, state)
    np.testing.assert_array_equal(resumed.volumes, whole.volumes)
    np.testing.assert_array_equal(resumed.fractions, whole.fractions)
    assert [h.class_shares for h in resumed.history] == [h.class_shares for h in whole.history]
    with pytest.raises(InputError, match="k="):
        ClassAbinitioConfig(k=1)
    with pytest.raises(InputError, match="batch_size"):
        ClassAbinitioConfig(k=20, abinitio=AbinitioConfig(batch_size=100))
