"""Conformations of an atomic model: a rigid turn of one domain, maps in one frame, and a
domain alone."""

from __future__ import annotations

from pathlib import Path

import mrcfile
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from cryoalign.cli.main import main as cli
from cryoalign.density.atomic import density_from_model, read_model_atoms
from cryoalign.density.conformations import (
    DomainSelection,
    conformation_map,
    domain_mask,
    hinge_axis,
    turn_domain,
)
from cryoalign.errors import InputError

MODEL = Path(__file__).resolve().parents[1] / "synthetic" / "6msm.pdb"
NBD2 = DomainSelection("A", 1202, 1450)


@pytest.fixture(scope="module")
def atoms():
    return read_model_atoms(MODEL)


def test_turn_is_rigid_about_the_domain_centroid_by_the_angle_and_axis(atoms):
    mask = domain_mask(atoms, NBD2)
    axis = hinge_axis(atoms.xyz, mask)
    moved = turn_domain(atoms.xyz, mask, 25.0)
    np.testing.assert_array_equal(moved[~mask], atoms.xyz[~mask])
    before, after = atoms.xyz[mask], moved[mask]
    np.testing.assert_allclose(after.mean(0), before.mean(0), atol=1e-9)
    # the rotation that best maps the old domain onto the new one (Kabsch, scipy)
    fit, rms = Rotation.align_vectors(after - after.mean(0), before - before.mean(0))
    assert rms < 1e-6
    np.testing.assert_allclose(fit.magnitude(), np.deg2rad(25.0), atol=1e-9)
    np.testing.assert_allclose(fit.as_rotvec() / fit.magnitude(), axis, atol=1e-9)
    # the whole model's centroid stays: the map's frame does not move
    np.testing.assert_allclose(moved.mean(0), atoms.xyz.mean(0), atol=1e-9)


def test_hinge_axis_is_perpendicular_to_the_link_and_the_long_axis(atoms):
    mask = domain_mask(atoms, NBD2)
    axis = hinge_axis(atoms.xyz, mask)
    link = atoms.xyz[mask].mean(0) - atoms.xyz[~mask].mean(0)
    centred = atoms.xyz[mask] - atoms.xyz[mask].mean(0)
    longest = np.linalg.svd(centred, full_matrices=False)[2][0]
    assert abs(np.linalg.norm(axis) - 1) < 1e-12
    assert abs(axis @ link) < 1e-9 * np.linalg.norm(link) and abs(axis @ longest) < 1e-9


def test_turn_about_a_given_axis_and_pivot_and_back(atoms):
    mask = domain_mask(atoms, NBD2)
    pivot = np.array([1.0, -2.0, 3.0])
    there = turn_domain(atoms.xyz, mask, 40.0, axis=[0, 0, 2.0], pivot=pivot)
    c, s = np.cos(np.deg2rad(40.0)), np.sin(np.deg2rad(40.0))
    rz = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
    np.testing.assert_allclose(there[mask], (atoms.xyz[mask] - pivot) @ rz.T + pivot, atol=1e-9)
    back = turn_domain(there, mask, -40.0, axis=[0, 0, 1.0], pivot=pivot)
    np.testing.assert_allclose(back, atoms.xyz, atol=1e-9)
    with pytest.raises(InputError, match="non-zero"):
        turn_domain(atoms.xyz, mask, 10.0, axis=[0, 0, 0])


def test_conformation_maps_share_the_frame_and_differ_more_with_the_angle():
    m0 = density_from_model(MODEL, 64, 3.0)
    np.testing.assert_array_equal(conformation_map(MODEL, 64, 3.0, NBD2, 0.0), m0)
    maps = {a: conformation_map(MODEL, 64, 3.0, NBD2, a) for a in (10.0, 25.0)}
    z, y, x = np.indices(m0.shape)
    for m in maps.values():
        # the same atoms, rigidly moved: the same total density, the same overall centroid
        assert abs(m.sum() - m0.sum()) < 1e-3 * m0.sum()
        centroids = [[(g * v).sum() / v.sum() for g in (x, y, z)] for v in (m, m0)]
        np.testing.assert_allclose(centroids[0], centroids[1], atol=0.05)
    cc = {a: np.corrcoef(m0.ravel(), m.ravel())[0, 1] for a, m in maps.items()}
    assert 0.5 < cc[25.0] < cc[10.0] < 0.999


def test_a_domain_alone_is_centred_and_holds_its_atoms_density(atoms):
    mask = domain_mask(atoms, NBD2)
    alone = conformation_map(MODEL, 64, 3.0, NBD2, alone=True, method="gaussian")
    # a Gaussian atom model keeps each atom's weight (atomic number) inside the box
    np.testing.assert_allclose(alone.sum(), atoms.atomic_number[mask].sum(), rtol=1e-4)
    z, y, x = np.indices(alone.shape)
    centroid = [(g * alone).sum() / alone.sum() for g in (x, y, z)]
    weights = atoms.atomic_number[mask]
    offset = (atoms.xyz[mask] * weights[:, None]).sum(0) / weights.sum() - atoms.xyz[mask].mean(0)
    np.testing.assert_allclose(centroid, 32 + offset / 3.0, atol=0.05)


def test_domain_parsing_and_errors(atoms):
    assert DomainSelection.parse("A:1202-1450") == NBD2 and str(NBD2) == "A:1202-1450"
    for bad in ("A1202-1450", "A:1450-1202", "A:x-3"):
        with pytest.raises(InputError, match="CHAIN:FIRST-LAST"):
            DomainSelection.parse(bad)
    with pytest.raises(InputError, match=r"domain C:1-9 holds no atom \(chains and residues: A 1-"):
        domain_mask(atoms, DomainSelection("C", 1, 9))
    with pytest.raises(InputError, match="needs a domain"):
        conformation_map(MODEL, 64, 3.0, None, 10.0)


def test_cli_simulate_map_writes_the_conformation(tmp_path):
    out = tmp_path / "b.mrc"
    assert cli(["simulate", "map", "--model", str(MODEL), "--box", "64", "--angpix", "3",
                "--turn-domain", "A:1202-1450", "--turn-deg", "25", "--out", str(out)]) == 0
    with mrcfile.open(out) as mrc:
        np.testing.assert_array_equal(mrc.data, conformation_map(MODEL, 64, 3.0, NBD2, 25.0))
        assert mrc.voxel_size.x == pytest.approx(3.0)
    assert cli(["simulate", "map", "--model", str(MODEL), "--box", "64", "--angpix", "3",
                "--turn-deg", "25", "--out", str(tmp_path / "c.mrc")]) == 2
    assert cli(["simulate", "map", "--model", str(MODEL), "--box", "64", "--angpix", "3",
                "--turn-domain", "A:1202-1450", "--out", str(out)]) == 2      # exists
