"""Two maps from disjoint halves must agree: the alignment (rotation, shift, hand) and the FSC."""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from cryoalign.align.map_alignment import mirror_z, rotate_map
from cryoalign.validate.agreement import map_agreement
from cryoalign.validate.fsc import fsc


def test_a_turned_shifted_mirrored_copy_agrees_and_another_structure_does_not(phantom_48):
    """A copy of the phantom turned by 40°, shifted 1.5 px and mirrored (as an ab initio run
    from the other half may come out) is found mirrored and agrees to within 1.5 Nyquist once
    aligned (9 Å at 4 Å/px), its FSC that of the returned aligned map; a different structure
    of the same size does not reach 30 Å (53 Å)."""
    from conftest import blob_phantom
    pixel = 4.0
    axis = np.array([0.3, 0.8, 0.52]) / np.linalg.norm([0.3, 0.8, 0.52])
    turn = Rotation.from_rotvec(np.radians(40) * axis)
    copy = mirror_z(rotate_map(phantom_48, turn.as_matrix(), np.array([1.5, 0.0, -1.0])))
    same = map_agreement(phantom_48, copy, pixel)
    assert same.mirrored
    assert same.resolution_angstrom < 3 * pixel
    assert fsc(phantom_48, same.aligned, pixel).resolution_angstrom(0.5) == same.resolution_angstrom
    different = map_agreement(phantom_48, blob_phantom(48, seed=123), pixel)
    assert different.resolution_angstrom > 30.0


def test_a_run_without_reference_needs_its_two_halves_ab_initio_maps_to_agree(phantom_48, monkeypatch):
    """``abinitio_start_map`` runs ab initio on each half (the refinement's split) and starts
    from the mean of the two maps once aligned; two maps of different structures (each
    beating noise) are refused with their agreement in the message; threshold 0 runs once on
    all the particles. The ab initio runs are replaced here by given maps."""
    from types import SimpleNamespace

    import pytest
    from conftest import blob_phantom

    import cryoalign.runs.abinitio_run as abinitio_run
    from cryoalign.errors import InputError
    from cryoalign.refinement.abinitio import SignalTest
    from cryoalign.refinement.config import RefineConfig
    from cryoalign.runs.refine_run import abinitio_start_map
    from cryoalign.simulate.particles2d import SPAConfig, random_particle_set

    particles = random_particle_set(SPAConfig(n_particles=1000), 48, 4.0, np.random.default_rng(0))
    data = SimpleNamespace(particles=particles, ndim=2)
    runs = []

    def fake_run(run_data, out, config, inputs, resume, progress):
        runs.append(len(run_data.particles))
        volume = maps[len(runs) - 1]
        return SimpleNamespace(map=volume, signal=SignalTest(1.0, 0.0, 20.0))

    monkeypatch.setattr(abinitio_run, "abinitio_from_data", fake_run)
    subset = lambda idx: SimpleNamespace(particles=particles.take(idx), ndim=2)   # noqa: E731
    lines = []
    shifted = np.roll(phantom_48, 2, axis=0)
    maps = [phantom_48, shifted]
    start = abinitio_start_map(data, None, RefineConfig(), {}, None, subset, lines.append)
    assert runs == [500, 500] and "agree to" in lines[0]
    np.testing.assert_allclose(start, phantom_48, atol=0.05 * np.abs(phantom_48).max())
    runs.clear()
    maps = [phantom_48, blob_phantom(48, seed=123)]
    with pytest.raises(InputError, match=r"ab initio maps of the two halves agree to [0-9.]+ Å"):
        abinitio_start_map(data, None, RefineConfig(), {}, None, subset, lines.append)
    runs.clear()
    maps = [phantom_48]
    one = abinitio_start_map(data, None, RefineConfig(abinitio_agreement_angstrom=0), {}, None, subset)
    assert runs == [1000] and one is phantom_48
