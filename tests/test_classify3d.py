"""3D classification: the class posteriors against direct computations, K = 1 against
`refine`, and a two-state mixture against its truth."""

from __future__ import annotations

import json

import numpy as np
import pytest
from scipy.special import softmax

from cryoalign.refinement.classes import (
    class_posteriors,
    matched_half_order,
    max_value_probability,
    random_assignment,
    reseeded,
    similarity_at,
)


def test_class_posteriors_are_the_tempered_softmax_with_the_class_prior(rng):
    evidence = rng.normal(0, 20, (40, 3))
    fractions = np.array([0.5, 0.3, 0.2])
    for s in (0.0, 0.4):
        want = softmax((1 - s) * evidence + np.log(fractions), axis=1)
        np.testing.assert_allclose(class_posteriors(evidence, fractions, s), want, rtol=1e-10)
    np.testing.assert_allclose(class_posteriors(evidence, fractions, 1.0), np.tile(fractions, (40, 1)))
    empty = class_posteriors(evidence, np.array([0.5, 0.5, 0.0]))
    assert np.all(empty[:, 2] == 0) and np.allclose(empty.sum(axis=1), 1)
    with pytest.raises(ValueError):
        class_posteriors(evidence, fractions, 1.5)


def test_similarity_anneals_linearly_to_zero():
    assert [similarity_at(i, 0.6, 3) for i in (1, 2, 3, 4, 9)] == pytest.approx([0.6, 0.4, 0.2, 0.0, 0.0])
    assert similarity_at(1, 0.6, 0) == 0.0


def test_an_empty_class_is_reseeded_from_half_of_the_largest(rng):
    p = np.eye(3)[rng.choice([0, 1], 300, p=[0.7, 0.3])]
    out, done = reseeded(p, 0.2, np.random.default_rng(1))
    assert done == [2]
    largest = p[:, 0] == 1
    moved = out[:, 2] == 1
    assert moved.sum() == largest.sum() // 2 and np.all(largest[moved])
    assert np.array_equal(out[~moved], p[~moved])
    kept, none = reseeded(np.eye(3)[rng.integers(0, 3, 300)], 0.2, rng)
    assert none == []


def test_half_classes_are_matched_by_their_maps(rng):
    maps = rng.normal(size=(4, 8, 8, 8))
    order = np.array([2, 0, 3, 1])
    half2 = maps[order] + 0.3 * rng.normal(size=maps.shape)
    assert np.array_equal(matched_half_order(maps, half2), np.argsort(order))
    got = half2[matched_half_order(maps, half2)]
    assert all(np.corrcoef(a.ravel(), b.ravel())[0, 1] > 0.9 for a, b in zip(maps, got))


def test_random_assignment_and_max_value_probability(rng):
    p = random_assignment(3000, 3, np.random.default_rng(4))
    assert np.all(p.sum(axis=1) == 1)
    np.testing.assert_allclose(p.mean(axis=0), 1 / 3, atol=0.03)
    posteriors = softmax(rng.normal(size=(10, 3)), axis=1)
    tops = rng.uniform(0.1, 1, (10, 3))
    want = [max(posteriors[i, c] * tops[i, c] for c in range(3)) for i in range(10)]
    np.testing.assert_allclose(max_value_probability(posteriors, tops), want)


def test_one_class_is_refine_bit_for_bit(cftr_refine_dataset):
    """K = 1 (no junk flagging) runs `refine`'s iteration exactly: poses, scores, the next
    references and noise model are equal (numpy kernel, no final iteration)."""
    from cryoalign.io.mrc import read_map
    from cryoalign.io.relion import read_particles
    from cryoalign.refinement.class_iteration import ClassConfig, initial_class_state, run_class_iterations
    from cryoalign.refinement.config import RefineConfig
    from cryoalign.refinement.iteration import initial_state
    from cryoalign.refinement.schedule import run_iterations
    from cryoalign.runs.inputs import particle_data
    folder = cftr_refine_dataset(200)
    particles = read_particles(folder / "sim" / "particles.star")
    particles = particles.replace(euler_deg=np.zeros_like(particles.euler_deg))
    start, _ = read_map(folder / "start.mrc")
    config = RefineConfig(diameter_angstrom=150, max_iter=2, final_iteration=False, kernel="numpy")
    data = particle_data(particles, config)
    refined, _ = run_iterations(initial_state(data, start, config), data, config)
    classes = ClassConfig(k=1, refine=config, flag_junk=False)
    classified, _ = run_class_iterations(initial_class_state(data, [start], classes), data, classes)
    got = classified.classes[0]
    for name in ("rotations", "origins_px", "scores", "references", "inv_sigma2"):
        assert np.array_equal(getattr(refined, name), getattr(got, name)), name
    assert np.all(classified.posteriors == 1.0)


@pytest.fixture(scope="module")
def two_state_mixture(tmp_path_factory, cftr_map):
    """150 + 150 particles of two CFTR-phantom states at 32 px (6 Å/px), SNR 1: the phantom
    and the phantom with a blob added off centre (a bound ligand, 12 Å across), plus 30 noise
    boxes, from ``write_mixture_dataset``; and the two true maps."""
    from cryoalign.fourier.filters import fourier_crop
    from cryoalign.runs.mixture_dataset import write_mixture_dataset
    from cryoalign.simulate.mixture import MixtureConfig
    from cryoalign.simulate.particles2d import SPAConfig
    volume, pixel = cftr_map
    a = fourier_crop(volume, 32).astype(np.float32)
    pixel = pixel * volume.shape[0] / 32
    z, y, x = np.indices(a.shape)
    ligand = np.exp(-((z - 16) ** 2 + (y - 22) ** 2 + (x - 12) ** 2) / (2 * 1.0 ** 2))
    b = (a + 1.5 * a.max() * ligand).astype(np.float32)
    folder = tmp_path_factory.mktemp("mixture")
    mixture = MixtureConfig((150, 150), junk_noise=30)
    write_mixture_dataset(folder, [a, b], pixel, mixture,
                          SPAConfig(n_particles=mixture.total, snr=1.0, seed=5))
    return folder, (a, b), pixel


def test_classify3d_from_the_two_true_maps_keeps_the_states_and_writes_the_run(two_state_mixture, tmp_path):
    """`classify3d --k 2 --reference a.mrc b.mrc` on the picks: >= 95% of the good particles
    in their state's class (best one-to-one match), the noise boxes flagged as junk and the
    good ones not, a particles STAR with every class column whose probabilities sum to 1, one
    map and FSC per class, and --continue picks up after the last iteration."""
    from cryoalign.cli.main import main as cli
    from cryoalign.io.fsc_table import read_fsc_csv
    from cryoalign.io.mrc import write_map
    from cryoalign.io.relion import read_particles
    from cryoalign.validate.classes import matched_assignment
    folder, maps, pixel = two_state_mixture
    for name, volume in zip(("a.mrc", "b.mrc"), maps):
        write_map(tmp_path / name, volume, pixel)
    out = tmp_path / "class"
    args = ["-q", "classify3d", "--particles", str(folder / "picked.star"), "--k", "2", "--reference",
            str(tmp_path / "a.mrc"), str(tmp_path / "b.mrc"), "--out", str(out), "--diameter", "150",
            "--skip-signal-test"]
    assert cli(args + ["--max-iter", "2"]) == 0
    assert cli(args + ["--max-iter", "3", "--continue"]) == 0
    found = read_particles(out / "particles.star")
    truth = read_particles(folder / "particles.star")
    state = truth.extra["rlnCryoalignTrueState"].astype(int)
    junk = found.extra["rlnCryoalignJunk"].astype(int) == 1
    match = matched_assignment(found.extra["rlnClassNumber"].astype(int), state, include=state > 0)
    assert match.accuracy >= 0.95, match.confusion
    assert junk[state == 0].mean() >= 0.9 and junk[state > 0].mean() <= 0.05
    probabilities = np.stack([found.extra[f"rlnCryoalignClassProbability00{k}"] for k in (1, 2)], axis=1)
    np.testing.assert_allclose(probabilities.sum(axis=1), 1.0, atol=1e-5)
    best = np.argmax(probabilities, axis=1) + 1
    assert np.array_equal(best, found.extra["rlnClassNumber"].astype(int))
    posterior = found.extra["rlnCryoalignClassPosterior"]
    assert np.all(found.extra["rlnMaxValueProbDistribution"] <= posterior + 1e-6)
    assert set(read_fsc_csv(out / "fsc.csv")) == {"class 1", "class 2"}
    for k in (1, 2):
        assert (out / f"class_00{k}.mrc").exists() and (out / f"class_00{k}_half2.mrc").exists()
    metrics = json.loads((out / "metrics.json").read_text())
    assert [r["iteration"] for r in metrics["classes"]] == [1, 2, 3]
    assert (out / "report.html").exists() and (out / "class_slices.png").exists()


def test_junk_is_under_the_floor_or_half_the_median(rng):
    from cryoalign.refinement.junk import junk_flags, null_z
    noise = rng.normal(1.0, 0.5, 400)
    scores = np.concatenate([rng.normal(9.0, 1.0, 600), rng.normal(3.0, 0.5, 100), rng.normal(1.0, 0.5, 100)])
    z = null_z(scores, noise)
    np.testing.assert_allclose(z, (scores - noise.mean()) / noise.std())
    flags = junk_flags(z, 3.0, 0.5)
    assert np.array_equal(flags, z < max(3.0, 0.5 * np.median(z)))
    assert flags[600:].mean() > 0.95 and flags[:600].mean() < 0.01
    assert np.array_equal(junk_flags(z, 100.0, 0.5), np.ones(len(z), bool))


def _good_particles_and_start(two_state_mixture, tmp_path):
    """The mixture's good particles at their true poses (``good.star``), the mixture's map
    low-passed to 60 Å (``start.mrc``), both in ``tmp_path``; returns their truth, true
    states and the two true maps."""
    from cryoalign.fourier.filters import lowpass
    from cryoalign.io.mrc import write_map
    from cryoalign.io.relion import read_particles, write_particles
    folder, (a, b), pixel = two_state_mixture
    write_map(tmp_path / "start.mrc", lowpass(0.5 * (a + b), 60.0, pixel).astype(np.float32), pixel)
    truth = read_particles(folder / "particles.star")
    truth = truth.take(truth.extra["rlnCryoalignTrueState"].astype(int) > 0)
    write_particles(tmp_path / "good.star", truth)
    return truth, truth.extra["rlnCryoalignTrueState"].astype(int), (a, b), pixel


def test_skip_align_from_one_map_separates_the_states_at_their_poses(two_state_mixture, tmp_path):
    """`--skip-align --k 2` on the good particles at their true poses (the junk removed, as
    the consensus refinement's junk test does before the classes), from the mixture's map
    low-passed to 60 Å (one reference copied twice, random first assignment): the classes
    find the two states (>= 90% of the particles in their state's class), and every pose
    stays the STAR's. (With the noise boxes left in, the split found is good against junk.)"""
    from cryoalign.cli.main import main as cli
    from cryoalign.io.relion import read_particles
    from cryoalign.validate.classes import matched_assignment
    truth, state, (a, b), pixel = _good_particles_and_start(two_state_mixture, tmp_path)
    out = tmp_path / "fixed"
    assert cli(["-q", "classify3d", "--particles", str(tmp_path / "good.star"), "--k", "2", "--reference",
                str(tmp_path / "start.mrc"), "--out", str(out), "--diameter", "150", "--skip-align",
                "--max-iter", "12", "--skip-signal-test"]) == 0
    found = read_particles(out / "particles.star")
    match = matched_assignment(found.extra["rlnClassNumber"].astype(int), state)
    assert match.accuracy >= 0.9, match.confusion
    np.testing.assert_allclose(found.euler_deg, truth.euler_deg, atol=1e-3)


def _soft_ball(shape: tuple[int, ...], centre: tuple[float, float, float], radius: float) -> np.ndarray:
    """1 inside ``radius`` px of ``centre`` (z, y, x), falling linearly to 0 over 2 px."""
    z, y, x = np.indices(shape)
    r = np.sqrt((z - centre[0]) ** 2 + (y - centre[1]) ** 2 + (x - centre[2]) ** 2)
    return np.clip((radius + 2 - r) / 2, 0, 1).astype(np.float32)


def test_a_focus_mask_classifies_by_the_region_inside_it_alone(two_state_mixture, tmp_path):
    """`--skip-align --mask` at the true poses: a mask on the ligand (the states' only
    difference) separates the states (>= 90%); a mask of the same size on a part of the
    protein that both states share cannot (<= 75%, chance being ~50%), so the classes are
    made from what is inside the mask alone."""
    from cryoalign.cli.main import main as cli
    from cryoalign.io.mrc import write_map
    from cryoalign.io.relion import read_particles
    from cryoalign.validate.classes import matched_assignment
    truth, state, (a, b), pixel = _good_particles_and_start(two_state_mixture, tmp_path)
    accuracy = {}
    for name, centre in (("ligand", (16, 22, 12)), ("shared", (16, 10, 20))):
        mask = _soft_ball(a.shape, centre, 3.0)
        if name == "shared":                                   # the states agree inside it
            assert np.abs((b - a) * mask).max() < 1e-3 * a.max()
        write_map(tmp_path / f"{name}.mrc", mask, pixel)
        out = tmp_path / name
        assert cli(["-q", "classify3d", "--particles", str(tmp_path / "good.star"), "--k", "2", "--reference",
                    str(tmp_path / "start.mrc"), "--out", str(out), "--diameter", "150", "--skip-align",
                    "--max-iter", "10", "--skip-signal-test", "--mask", str(tmp_path / f"{name}.mrc")]) == 0
        found = read_particles(out / "particles.star")
        accuracy[name] = matched_assignment(found.extra["rlnClassNumber"].astype(int), state).accuracy
    print(f"focused classification: {accuracy}")
    assert accuracy["ligand"] >= 0.9 and accuracy["shared"] <= 0.75, accuracy
