"""Point groups: RELION's operators, group properties, symmetric maps and reconstructions."""

from __future__ import annotations

import json

import numpy as np
import pytest
from conftest import EXACT_GROUPS, blob_phantom, symmetric_blob_phantom
from relion_tools import run_relion
from scipy.spatial.transform import Rotation

from cryoalign.cli.main import main as cli
from cryoalign.density.symmetrise import symmetrise_map
from cryoalign.errors import InputError
from cryoalign.geometry.rotations import random_rotations
from cryoalign.geometry.symmetry import orbit, point_group
from cryoalign.io.fsc_table import read_fsc_csv
from cryoalign.io.mrc import read_map, write_map
from cryoalign.validate.fsc import fsc

RELION_GROUPS = ([f"C{n}" for n in range(1, 13)] + [f"D{n}" for n in range(2, 13)]
                 + ["T", "O", "I1", "I2", "I3", "I4"])


def relion_operators(text: str) -> np.ndarray:
    """The ``R(i)=`` matrices of ``relion_refine --print_symmetry_ops``'s output."""
    lines = text.splitlines()
    return np.array([[[float(x) for x in lines[i + k].split()] for k in (1, 2, 3)]
                     for i, line in enumerate(lines) if line.strip().startswith("R(")])


def same_set(a: np.ndarray, b: np.ndarray, tol: float) -> bool:
    """Whether two sets of matrices are equal as sets (every element of each within ``tol``,
    entrywise, of one of the other; the same sizes)."""
    distance = np.abs(a[:, None] - b[None]).max(axis=(2, 3))
    close = (distance.min(axis=1) < tol).all() and (distance.min(axis=0) < tol).all()
    return len(a) == len(b) and bool(close)


@pytest.mark.relion
def test_operators_equal_relions_printed_ones(tmp_path):
    for name in RELION_GROUPS:
        theirs = relion_operators(run_relion(["relion_refine", "--sym", name, "--print_symmetry_ops"],
                                             tmp_path, timeout=60))
        assert same_set(point_group(name).operators, theirs, 1e-5), name
    default_i = relion_operators(run_relion(["relion_refine", "--sym", "I", "--print_symmetry_ops"],
                                            tmp_path, timeout=60))
    assert same_set(point_group("I").operators, default_i, 1e-5) and point_group("I").name == "I2"


#: How many elements of each group turn by each angle (degrees; textbook counts).
ANGLE_COUNTS = {
    "C1": {0: 1}, "c7": {0: 1, 51.43: 2, 102.86: 2, 154.29: 2}, "D2": {0: 1, 180: 3},
    "D7": {0: 1, 51.43: 2, 102.86: 2, 154.29: 2, 180: 7}, "T": {0: 1, 120: 8, 180: 3},
    "O": {0: 1, 90: 6, 120: 8, 180: 9}, "I1": {0: 1, 72: 12, 120: 20, 144: 12, 180: 15},
    "I3": {0: 1, 72: 12, 120: 20, 144: 12, 180: 15},
}


@pytest.mark.parametrize("name", sorted(ANGLE_COUNTS))
def test_each_group_is_closed_proper_and_has_its_textbook_rotation_angles(name):
    ops = point_group(name).operators
    assert np.array_equal(ops[0], np.eye(3))
    np.testing.assert_allclose(ops @ ops.transpose(0, 2, 1), np.broadcast_to(np.eye(3), ops.shape),
                               atol=1e-12)
    np.testing.assert_allclose(np.linalg.det(ops), 1.0, atol=1e-12)
    products = (ops[:, None] @ ops[None]).reshape(-1, 3, 3)          # closed under products
    assert same_set(np.unique(products.round(9), axis=0), ops, 1e-8)
    angles = np.degrees(Rotation.from_matrix(ops).magnitude())      # scipy's axis-angle
    counts = {a: int(np.sum(np.isclose(angles, a, atol=0.01))) for a in ANGLE_COUNTS[name]}
    assert counts == ANGLE_COUNTS[name] and point_group(name).order == sum(counts.values())


def test_axis_conventions_are_relions():
    """C n about z, D n's extra two-fold along x, O's four-folds along x, y, z, I2's
    two-folds along x, y, z, I3/I4's five-fold along z."""
    def has(group, axis, degrees):
        want = Rotation.from_rotvec(np.radians(degrees) * np.asarray(axis, float)).as_matrix()
        return bool((np.abs(point_group(group).operators - want).max(axis=(1, 2)) < 1e-9).any())
    assert has("C5", [0, 0, 1], 72) and not has("C5", [1, 0, 0], 180)
    assert has("D5", [1, 0, 0], 180) and not has("D5", [0, 1, 0], 180)
    assert all(has("O", axis, 90) for axis in np.eye(3))
    assert all(has("I2", axis, 180) for axis in np.eye(3)) and not has("I2", [0, 0, 1], 72)
    assert has("I3", [0, 0, 1], 72) and has("I4", [0, 0, 1], 72) and not has("I1", [0, 0, 1], 72)
    assert has("T", [0, 0, 1], 120)


@pytest.mark.parametrize("bad", ["C0", "D1", "X2", "I5", "C", "C1000", ""])
def test_unknown_groups_are_refused_naming_what_is_accepted(bad):
    with pytest.raises(InputError, match="expected a point group Cn"):
        point_group(bad)


def test_orbit_lists_every_mate_of_each_pose(rng):
    group = point_group("D3")
    poses = random_rotations(5, rng)
    mates = orbit(poses, group)
    assert mates.shape == (5, 6, 3, 3)
    np.testing.assert_allclose(mates[:, 0], poses, atol=1e-12)
    np.testing.assert_allclose(mates[2, 4], poses[2] @ group.operators[4], atol=1e-12)


def test_a_symmetrised_map_is_symmetric_and_symmetrising_it_again_changes_nothing():
    volume = blob_phantom(32, n_blobs=10, seed=3)
    ops = point_group("C4").operators
    sym = symmetrise_map(volume, ops)
    z, y, x = np.indices(sym.shape)                     # V(S r), S = 90° about z, centre 16:
    quarter = sym[z, (16 + (x - 16)) % 32, (16 - (y - 16)) % 32]   # S (x, y) = (-y, x)
    inside = np.s_[4:-4, 4:-4, 4:-4]
    assert np.corrcoef(quarter[inside].ravel(), sym[inside].ravel())[0, 1] > 0.999
    assert np.corrcoef(volume[inside].ravel(), sym[inside].ravel())[0, 1] < 0.9   # it was not C4
    again = symmetrise_map(sym, ops)
    assert np.abs(again - sym).max() < 0.02 * np.abs(sym).max()
    five = symmetrise_map(volume, point_group("C5").operators)     # off-grid rotations: spline error
    assert np.abs(symmetrise_map(five, point_group("C5").operators) - five).max() < 0.02 * np.abs(five).max()


def test_the_independent_phantoms_are_symmetric_under_cryoalign_s_operators():
    for name in ("C4", "D2"):
        volume = symmetric_blob_phantom(32, name, seed=2)
        assert same_set(point_group(name).operators, np.array(EXACT_GROUPS[name], float), 1e-12)
        np.testing.assert_allclose(symmetrise_map(volume, point_group(name).operators), volume, atol=1e-5)
        assert np.abs(symmetrise_map(volume, point_group("C2" if name == "D2" else "C4").operators)
                      - volume).max() < 1e-5            # D2 contains C2 about z
        assert np.abs(symmetrise_map(volume, point_group("D4").operators) - volume).max() > 0.01


@pytest.mark.relion
def test_reconstruct_with_symmetry_matches_relion_reconstruct_shell_by_shell(tmp_path):
    """1,000 particles of a C4 phantom (64 px, SNR 0.05, CTF): `cryoalign reconstruct --sym C4`
    and `relion_reconstruct --sym C4 --ctf` agree to 0.9 Nyquist, as the C1 interop test;
    and the C4 map is closer to the truth than the C1 one."""
    box, pixel = 64, 3.0
    phantom = symmetric_blob_phantom(box, "C4", n_blobs=14, seed=4).astype(np.float32)
    write_map(tmp_path / "c4.mrc", phantom, pixel)
    assert cli(["-q", "simulate", "spa", "--map", str(tmp_path / "c4.mrc"), "--out", str(tmp_path / "sim"),
                "--n", "1000", "--snr", "0.05", "--seed", "8"]) == 0
    run_relion(["relion_reconstruct", "--i", "particles.star", "--o", "relion_c4.mrc", "--ctf",
                "--sym", "C4"], tmp_path / "sim")
    for sym in ("C4", "C1"):
        assert cli(["-q", "reconstruct", "--particles", str(tmp_path / "sim" / "particles.star"),
                    "--out", str(tmp_path / f"ours_{sym}.mrc"), "--sym", sym, "--no-wiener"]) == 0
    theirs, _ = read_map(tmp_path / "sim" / "relion_c4.mrc")
    ours, _ = read_map(tmp_path / "ours_C4.mrc")
    truth, _ = read_map(tmp_path / "sim" / "truth.mrc")
    shells = int(0.9 * box / 2)
    agree = fsc(theirs, ours, pixel).values[1:shells + 1]
    print(f"FSC(relion_reconstruct --sym C4, cryoalign reconstruct --sym C4) to 0.9 Nyquist: "
          f"min {agree.min():.4f}")
    assert agree.min() >= 0.9, agree
    c1, _ = read_map(tmp_path / "ours_C1.mrc")
    vs_truth = {name: fsc(m, truth, pixel).values[1:shells + 1].mean()
                for name, m in (("C4", ours), ("C1", c1))}
    assert vs_truth["C4"] > vs_truth["C1"] + 0.05, vs_truth


@pytest.mark.parametrize("name", ["C4", "D2", "O"])
def test_a_symmetrised_accumulator_equals_inserting_every_image_at_all_its_mates(name, rng):
    """Summing the accumulated grid over the group (RELION's way) gives the map that
    inserting each image at every ``A @ S`` gives, to interpolation."""
    from cryoalign.fourier.slicing import extract_slices, prepare_transform
    from cryoalign.reconstruct.backproject import Accumulator, insert_images, reconstruct_map, symmetrised
    volume = blob_phantom(32, n_blobs=10, seed=5)
    group = point_group(name)
    poses = random_rotations(200, rng)
    slices = extract_slices(prepare_transform(volume), poses)
    once, every_mate = Accumulator.empty(32), Accumulator.empty(32)
    insert_images(once, poses, slices, None)
    for op in group.operators:
        insert_images(every_mate, poses @ op, slices, None)
    a, b = reconstruct_map(symmetrised(once, group.operators)), reconstruct_map(every_mate)
    assert np.corrcoef(a.ravel(), b.ravel())[0, 1] > 0.99999
    assert np.abs(a - b).max() < 1e-2 * np.abs(b).max()
    assert symmetrised(once, point_group("C1").operators) is once


@pytest.mark.relion
@pytest.mark.parametrize("name", ["C4", "D2", "I1"])
def test_expand_gives_relion_particle_symmetry_expand_s_rows(tmp_path, name, rng, monkeypatch):
    """Each particle's rows hold the same poses as RELION's expansion, as sets (RELION
    orders the mates its own way), with the origins and names copied; both run in the
    project folder, as RELION's jobs are."""
    from cryoalign.geometry.rotations import euler_to_matrix, geodesic_distance_deg
    from cryoalign.io.relion import read_particles, write_particles
    from cryoalign.simulate.particles2d import SPAConfig, random_particle_set
    given = random_particle_set(SPAConfig(n_particles=5, max_shift_px=3.0), 32, 3.0, rng,
                                stack_name="p.mrcs")
    write_particles(tmp_path / "in.star", given.replace(root=str(tmp_path)), project=tmp_path)
    monkeypatch.chdir(tmp_path)
    assert cli(["expand", "--particles", "in.star", "--sym", name, "--out", "ours.star"]) == 0
    run_relion(["relion_particle_symmetry_expand", "--i", "in.star", "--o", "theirs.star", "--sym", name],
               tmp_path)
    ours, theirs = read_particles(tmp_path / "ours.star"), read_particles(tmp_path / "theirs.star")
    order = point_group(name).order
    assert len(ours) == len(theirs) == 5 * order and ours.image_names == theirs.image_names
    np.testing.assert_allclose(ours.origins_angstrom, theirs.origins_angstrom, atol=1e-4)
    np.testing.assert_allclose(ours.euler_deg[::order], given.euler_deg, atol=1e-6)   # identity first
    a = euler_to_matrix(ours.euler_deg).reshape(5, order, 1, 3, 3)
    b = euler_to_matrix(theirs.euler_deg).reshape(5, 1, order, 3, 3)
    distance = geodesic_distance_deg(np.broadcast_to(a, (5, order, order, 3, 3)),
                                     np.broadcast_to(b, (5, order, order, 3, 3)))
    assert distance.min(axis=2).max() < 1e-3 and distance.min(axis=1).max() < 1e-3


@pytest.fixture(scope="module")
def c4_runs(tmp_path_factory):
    """400 particles of a 32 px C4 phantom (6 Å/px, SNR 0.1), refined from the truth
    low-passed to 40 Å with --sym C4 and without (C1), 4 iterations each."""
    from cryoalign.fourier.filters import lowpass
    root = tmp_path_factory.mktemp("c4")
    phantom = symmetric_blob_phantom(32, "C4", n_blobs=12, seed=6).astype(np.float32)
    write_map(root / "c4.mrc", phantom, 6.0)
    write_map(root / "start.mrc", lowpass(phantom, 40.0, 6.0).astype(np.float32), 6.0)
    assert cli(["-q", "simulate", "spa", "--map", str(root / "c4.mrc"), "--out", str(root / "sim"),
                "--n", "400", "--snr", "0.1", "--seed", "2", "--max-shift-px", "2"]) == 0
    for sym in ("C4", "C1"):
        assert cli(["-q", "refine", "--particles", str(root / "sim" / "particles.star"), "--reference",
                    str(root / "start.mrc"), "--out", str(root / sym), "--diameter", "150",
                    "--max-iter", "4", "--sym", sym]) == 0
    return root


def test_refine_with_symmetry_searches_the_asymmetric_unit_and_beats_c1(c4_runs):
    """--sym C4: the global pass scores about |G| = 4 times fewer poses, the map is closer to
    the truth (FSC) than a C1 run's on the same particles, and the poses (nearest mate) are
    no worse (at 6 Å/px and 21 Å they are limited by the resolution, not the data)."""

    from cryoalign.runs.evaluation import evaluate_run
    history = {sym: json.loads((c4_runs / sym / "metrics.json").read_text())["iterations"]
               for sym in ("C4", "C1")}
    ratio = history["C1"][0]["scores_evaluated"] / history["C4"][0]["scores_evaluated"]
    assert 3.5 < ratio <= 4.0, ratio
    assert "C4 asymmetric unit" in history["C4"][0]["search"]
    truth = c4_runs / "sim" / "particles.star"
    c4 = evaluate_run(c4_runs / "C4", truth, c4_runs / "sim" / "truth.mrc").summary
    c1 = evaluate_run(c4_runs / "C1", truth, c4_runs / "sim" / "truth.mrc", symmetry="C4").summary
    plain = evaluate_run(c4_runs / "C1", truth, c4_runs / "sim" / "truth.mrc").summary
    print({k: (c4[k], c1[k]) for k in ("median_angular_error_deg", "fsc_truth_0.5_angstrom")})
    assert c4["symmetry"] == "C4" and c4["median_angular_error_deg"] < c1["median_angular_error_deg"] + 0.3
    assert c4["median_angular_error_deg"] < 8.0 and c4["global_rotation_deg"] < 2.0
    assert c4["fsc_truth_0.5_angstrom"] < c1["fsc_truth_0.5_angstrom"]
    assert plain["median_angular_error_deg"] > 20.0       # C1 scoring counts mates as errors


@pytest.mark.relion
def test_relion_reconstruct_with_symmetry_on_our_refined_star_gives_our_map(c4_runs):
    out = c4_runs / "C4"
    run_relion(["relion_reconstruct", "--i", "particles.star", "--o", "relion.mrc", "--ctf", "--sym", "C4"],
               out)
    theirs, _ = read_map(out / "relion.mrc")
    ours, pixel = read_map(out / "map.mrc")
    # where the signal dominates (half-map FSC >= 0.5) the two reconstructions of the same poses
    # agree; near the 0.143 crossing both are mostly noise, weighted by their own filters
    half = read_fsc_csv(out / "fsc.csv")["half maps"].values
    agree = fsc(theirs, ours, pixel)
    inside = half[1:] >= 0.5
    assert inside.sum() >= 5
    print(f"FSC(relion_reconstruct --sym C4 on our STAR, our map) where the half FSC >= 0.5: "
          f"min {agree.values[1:][inside].min():.3f}")
    assert agree.values[1:][inside].min() > 0.85          # as the C1 test in test_refine.py (0.8)


@pytest.mark.slow
def test_abinitio_with_symmetry_makes_a_symmetric_model_of_the_structure(c4_runs):
    """`abinitio --sym C4` on the C4 particles: the model is C4-symmetric about z, and it is
    the structure (FSC against the truth after the best rotation and hand; 23.5 Å with C4,
    30.4 Å without, when this test was written: at 32 px the alignment itself costs some).
    Given the picks (no origins, as a picker hands them over): with the true origins in the
    STAR as centres of the origin search it came out 3 Å worse on 4 seeds of 5 (28.0 against
    24.3 Å for seed 3, 2026-12-22), not understood yet."""
    from cryoalign.runs.evaluation import aligned_to
    out = c4_runs / "abinitio"
    assert cli(["-q", "abinitio", "--particles", str(c4_runs / "sim" / "picked.star"), "--out", str(out),
                "--diameter", "150", "--sym", "C4", "--seed", "3"]) == 0
    model, pixel = read_map(out / "initial_model.mrc")
    truth, _ = read_map(c4_runs / "sim" / "truth.mrc")
    z, y, x = np.indices(model.shape)                        # 90° about z, exactly (centre 16)
    quarter = model[z, (16 + (x - 16)) % 32, (16 - (y - 16)) % 32]
    assert np.corrcoef(quarter.ravel(), model.ravel())[0, 1] > 0.99
    resolution = fsc(aligned_to(model, truth, pixel), truth, pixel).resolution_angstrom(0.5)
    print(f"abinitio --sym C4: FSC 0.5 vs truth {resolution:.1f} Å after alignment")
    assert resolution < 28.0


@pytest.mark.slow
def test_local_refinement_with_symmetry_is_not_held_at_the_asymmetric_unit_border(c4_runs):
    """Local-only refinement (--global-iterations 0) from the true poses turned 4° away and
    each replaced by a random symmetry mate: the particles whose true pose lies within 5° of
    the asymmetric unit's border end as close to the truth as the others (5.8° and 5.4°
    when written: at 32 px, 6 Å/px, the data's own limit is about 6°, as the global runs')."""
    from cryoalign.geometry.rotations import (
        euler_to_matrix,
        matrix_to_euler,
        random_rotations,
        rotvec_to_matrix,
    )
    from cryoalign.io.relion import read_particles, write_particles
    from cryoalign.runs.evaluation import evaluate_run
    rng = np.random.default_rng(11)
    truth = read_particles(c4_runs / "sim" / "particles.star")
    group = point_group("C4")
    true_rot = euler_to_matrix(truth.euler_deg)
    axes = random_rotations(len(truth), rng)[:, 0]            # random unit vectors
    turns = rotvec_to_matrix(np.radians(4.0) * axes)
    mates = group.operators[rng.integers(0, 4, len(truth))]
    start = truth.replace(euler_deg=matrix_to_euler(turns @ true_rot @ mates))
    write_particles(c4_runs / "near_truth.star", start, project=c4_runs / "sim")
    out = c4_runs / "local"
    assert cli(["-q", "refine", "--particles", str(c4_runs / "near_truth.star"), "--reference",
                str(c4_runs / "start.mrc"), "--out", str(out), "--diameter", "150", "--sym", "C4",
                "--global-iterations", "0", "--max-iter", "2"]) == 0
    errors = evaluate_run(out, c4_runs / "sim" / "particles.star").poses.angular_error_deg
    angles = np.sort(np.degrees(np.arccos(np.clip(
        (np.einsum("nij,gji->ng", true_rot, group.operators) - 1) / 2, -1, 1))), axis=1)
    border = angles[:, 1] - angles[:, 0] < 5.0                # two mates about as near the identity
    assert 20 < border.sum() < len(truth) - 20
    print(f"median error near the border {np.median(errors[border]):.2f}°, "
          f"elsewhere {np.median(errors[~border]):.2f}°")
    assert np.median(errors) < 8.0
    assert np.median(errors[border]) < np.median(errors[~border]) + 1.0
