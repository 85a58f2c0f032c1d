"""Ab initio: an initial map from the particles alone (``cryoalign abinitio``)."""

from __future__ import annotations

import numpy as np
import pytest

from cryoalign.align.map_alignment import hand_test
from cryoalign.errors import InputError
from cryoalign.io.mrc import read_map
from cryoalign.io.relion import load_particle_images, read_particles
from cryoalign.refinement.abinitio import (
    AbinitioConfig,
    SignalTest,
    abinitio_step,
    healpix_order_for,
    initial_abinitio_state,
    run_abinitio,
    schedule,
    signal_test,
)
from cryoalign.refinement.config import RefineConfig
from cryoalign.refinement.noise_model import mean_power_whitening
from cryoalign.runs.inputs import particle_data
from cryoalign.validate.fsc import fsc

#: A small run for 32-px particles (6 Å/px): 2 starts of 6 iterations, 12 more to 18 Å.
SMALL = AbinitioConfig(diameter_angstrom=170, starts=2, start_iterations=6, iterations=12,
                       batch_size=150, max_batch_size=250, held_out=50, candidates=5,
                       max_resolution_angstrom=18.0, max_shift_px=2.0, threads=2, seed=4)


def test_schedule_marches_from_the_initial_to_the_final_resolution_as_the_batch_grows():
    config = AbinitioConfig()
    plan = [schedule(config, i) for i in range(config.steps)]
    starts = [p for p in plan if p[0] >= 0]
    assert [p[0] for p in starts] == [s for s in range(config.starts) for _ in range(config.start_iterations)]
    assert {p[1] for p in starts} == {config.initial_resolution_angstrom} and {p[2] for p in starts} == {300}
    main = [p for p in plan if p[0] < 0]
    assert len(main) == config.iterations
    res, batch = [p[1] for p in main], [p[2] for p in main]
    assert res[0] == pytest.approx(40.0) and res[-1] == pytest.approx(15.0)
    assert all(a >= b for a, b in zip(res, res[1:])) and all(a <= b for a, b in zip(batch, batch[1:]))
    assert batch[-1] == config.max_batch_size


def test_angular_step_follows_the_resolution_at_the_particle_radius():
    # the angle 40 Å subtends at 80 Å is 28.6 deg: HEALPix order 1 (30 deg); 15 Å: 10.7 -> 15;
    # 8 Å: 5.7 -> 7.5 (order 3, the finest used)
    assert [healpix_order_for(r, 160.0) for r in (40.0, 15.0, 8.0, 2.0)] == [1, 2, 3, 3]


@pytest.fixture(scope="module")
def small(cftr_refine_dataset):
    folder = cftr_refine_dataset(400)
    particles = read_particles(folder / "sim" / "particles.star")
    images = load_particle_images(particles, np.arange(len(particles)))
    data = particle_data(particles, RefineConfig(diameter_angstrom=170), images=images)
    return folder, particles, images, data


def test_ab_initio_map_matches_the_truth_after_the_best_rotation_and_hand(small):
    folder, _, _, data = small
    truth, pixel = read_map(folder / "truth.mrc")
    state = run_abinitio(data, SMALL)
    hand = hand_test(state.volume, truth, pixel, lowpass_angstrom=20.0)
    best = hand.flipped if hand.flipped.correlation > hand.original.correlation else hand.original
    from cryoalign.align.map_alignment import mirror_z, rotate_map
    moved = rotate_map(mirror_z(state.volume) if best is hand.flipped else state.volume, best.rotation,
                       best.shift_px)
    resolution = fsc(moved, truth, pixel).resolution_angstrom(0.5)
    # a map low-passed to 18 Å crosses 0.5 near 18 Å at best; this short run gets within a
    # few Å of it (21-27 Å over seeds 4-8), where the random blob it starts from is > 40 Å
    assert resolution < 30.0, resolution
    assert state.best_start in (0, 1) and len(state.history) == SMALL.steps
    held = [h.held_out_score for h in state.history if h.held_out_score is not None]
    assert len(held) == SMALL.starts and state.best_score == max(held)
    signal = signal_test(data, state.volume, SMALL, state.history[-1].resolution_angstrom)
    assert signal.structure_found and signal.z > 10 and signal.data_score > signal.noise_score


def test_a_reference_free_refinement_of_pure_noise_is_refused_not_given_a_resolution(small):
    """Noise refined against a shared start gives a gold-standard FSC of its own (about 29 Å
    here, measured): the ab initio map's signal test stops the run before that."""
    import cryoalign
    _, particles, _, data = small
    noise = np.random.default_rng(0).standard_normal((len(particles), 32, 32)).astype(np.float32)
    noise_data = particle_data(particles, RefineConfig(diameter_angstrom=170), images=noise)
    state = run_abinitio(noise_data, SMALL)
    test = signal_test(noise_data, state.volume, SMALL, state.history[-1].resolution_angstrom)
    assert not test.structure_found and abs(test.z) < SignalTest.THRESHOLD
    original = AbinitioConfig.from_refine
    with pytest.MonkeyPatch.context() as m:             # refine's ab initio with the small batches
        m.setattr(AbinitioConfig, "from_refine", classmethod(
            lambda cls, refine, subtomograms=False, **changes: original(refine, subtomograms, SMALL,
                                                                         **changes)))
        with pytest.raises(InputError, match="NO STRUCTURE FOUND"):
            cryoalign.refine(particles, None, images=noise, diameter_angstrom=170, threads=2)


def test_continuing_from_any_iteration_repeats_the_uninterrupted_run(small):
    _, _, _, data = small
    config = AbinitioConfig(**{**SMALL.to_dict(), "iterations": 2})
    straight = run_abinitio(data, config)
    inv_sigma2 = mean_power_whitening(data, config.chunk_size)
    state = initial_abinitio_state(data, config)
    for _ in range(7):                                   # across the first start's end
        state = abinitio_step(state, data, config, inv_sigma2)
    resumed = run_abinitio(data, config, state)
    np.testing.assert_array_equal(resumed.volume, straight.volume)
    assert resumed.best_start == straight.best_start


def test_too_few_particles_and_bad_options_are_refused(small):
    _, particles, images, _ = small
    from cryoalign.runs.abinitio_run import abinitio
    with pytest.raises(InputError, match="held_out"):
        abinitio(particles.take(np.arange(120)), images=images[:120], config=SMALL)
    with pytest.raises(InputError, match="max_resolution_angstrom"):
        AbinitioConfig(max_resolution_angstrom=50.0)
    with pytest.raises(InputError, match="abinitio option starts_"):
        abinitio(particles, images=images, starts_=2)


class Interrupted(Exception):
    """A run stopped in the middle of an iteration (as by a kill)."""


def test_command_line_writes_the_initial_model_and_continues_an_interrupted_run(small, tmp_path,
                                                                                monkeypatch):
    """A run stopped in the middle of iteration K + 1 (computed, not yet committed) and
    continued with ``--continue`` runs only the iterations after K (each logged once) and
    ends with the uninterrupted run's initial model, byte for byte; a finished run continued
    does nothing more; a new run refuses a used folder."""
    from cryoalign.cli.main import main
    folder, _, _, _ = small
    config = AbinitioConfig(**{**SMALL.to_dict(), "iterations": 2, "starts": 1})
    argv = ["-q", "abinitio", "--particles", str(folder / "sim" / "particles.star"), "--diameter", "170",
            "--starts", "1", "--iterations", "2", "--max-resolution", "18", "--threads", "2", "--seed", "4"]
    from cryoalign.runs import abinitio_run
    monkeypatch.setattr(abinitio_run, "AbinitioConfig", lambda: config)   # the small batches
    straight, stopped = tmp_path / "ab", tmp_path / "stopped"
    assert main(argv + ["--out", str(straight)]) == 0
    model, voxel = read_map(straight / "initial_model.mrc")
    assert voxel == pytest.approx(6.0) and model.shape == (32, 32, 32)
    assert (straight / "iterations" / f"it_{config.steps:03d}" / "state.npz").exists()
    report = (straight / "report.html").read_text(encoding="utf-8")
    assert report.count("<tr><td>") == config.steps and "held-out particles score" in report
    assert 'src="central_slices.png"' in report and 'src="abinitio_progress.png"' in report

    stop_after = 4                                     # inside the first start's 6 iterations
    real_run = abinitio_run.run_abinitio

    def stopping(data, cfg, state=None, checkpoint=None, progress=None):
        def commit(new):
            if new.iteration == stop_after + 1:
                raise Interrupted                      # iteration K + 1 done, never committed
            checkpoint(new)
        return real_run(data, cfg, state, commit, progress)
    with monkeypatch.context() as m:
        m.setattr(abinitio_run, "run_abinitio", stopping)
        with pytest.raises(Interrupted):
            main(argv + ["--out", str(stopped)])
    assert not (stopped / "initial_model.mrc").exists()
    assert sorted(p.name for p in (stopped / "iterations").glob("it_*")) == [
        f"it_{i:03d}" for i in range(1, stop_after + 1)]
    assert main(argv + ["--out", str(stopped), "--continue"]) == 0
    assert (stopped / "initial_model.mrc").read_bytes() == (straight / "initial_model.mrc").read_bytes()
    logged = [int(line.split(":")[0].split()[1]) for line in
              (stopped / "run.log").read_text(encoding="utf-8").splitlines() if line.startswith("iteration ")]
    assert logged == list(range(1, config.steps + 1)), logged     # none run twice, none skipped

    assert main(argv + ["--out", str(straight), "--continue"]) == 0   # finished: nothing more to do
    np.testing.assert_array_equal(read_map(straight / "initial_model.mrc")[0], model)
    assert main(argv + ["--out", str(straight)]) == 2                  # a new run refuses a used folder


def test_the_config_from_a_refinement_takes_every_field_they_share():
    """Every field AbinitioConfig shares with RefineConfig (by name) comes from the
    refinement, none lost (``max_shift_px`` once was); the rest keep ab initio's defaults,
    the subtomograms' for 3D data."""
    from dataclasses import fields
    refine = RefineConfig(diameter_angstrom=150.0, seed=9, max_shift_px=7.5, apply_ctf=False, chunk_size=33,
                          threads=3, pad=1, kernel="jax", symmetry="C2")
    shared = {f.name for f in fields(AbinitioConfig)} & {f.name for f in fields(RefineConfig)}
    assert {"max_shift_px", "diameter_angstrom", "seed", "symmetry"} <= shared
    for subtomograms, defaults in ((False, AbinitioConfig()), (True, AbinitioConfig.for_subtomograms())):
        made = AbinitioConfig.from_refine(refine, subtomograms=subtomograms, held_out=40)
        assert all(getattr(made, name) == getattr(refine, name) for name in shared)
        assert made.held_out == 40 and made.candidates == defaults.candidates
        assert made.iterations == defaults.iterations
