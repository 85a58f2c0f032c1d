"""The optics table round-trips as read (groups with equal V/Cs/Q0 stay apart, every
column kept, rlnMicrographOriginalPixelSize kept); a RELION 3.0 STAR still works; the
columns that refined poses leave stale follow write_particles' rule, in refine's output only."""

from __future__ import annotations

import numpy as np
import pytest

from cryoalign.cli.main import main as cli
from cryoalign.io.mrc import write_stack
from cryoalign.io.relion import read_particles, write_particles
from cryoalign.io.star import read_star

OPTICS = """# version 30001

data_optics

loop_
_rlnOpticsGroupName #1
_rlnOpticsGroup #2
_rlnMtfFileName #3
_rlnMicrographOriginalPixelSize #4
_rlnVoltage #5
_rlnSphericalAberration #6
_rlnAmplitudeContrast #7
_rlnBeamTiltX #8
_rlnBeamTiltY #9
_rlnImagePixelSize #10
_rlnImageSize #11
_rlnImageDimensionality #12
_rlnCtfDataArePhaseFlipped #13
sessionA 1 mtf_k3_300kV.star 0.5 300 2.7 0.1 0.12 -0.05 1.0 16 2 0
sessionB 2 mtf_k2_300kV.star 0.5 300 2.7 0.1 -0.3 0.2 1.0 16 2 1

# version 30001

data_particles

loop_
_rlnImageName #1
_rlnDefocusU #2
_rlnDefocusV #3
_rlnDefocusAngle #4
_rlnOpticsGroup #5
_rlnAngleRot #6
_rlnAngleTilt #7
_rlnAnglePsi #8
_rlnMicrographName #9
000001@stack.mrcs 12000 11800 10 2 10 20 30 micA.mrc
000002@stack.mrcs 13000 12800 20 1 40 50 60 micA.mrc
000003@stack.mrcs 14000 13800 30 2 70 80 90 micB.mrc
"""


@pytest.fixture
def two_sessions(tmp_path):
    write_stack(tmp_path / "stack.mrcs", np.zeros((3, 16, 16), np.float32), 1.0)
    (tmp_path / "in.star").write_text(OPTICS)
    return tmp_path / "in.star"


def test_two_optics_groups_with_equal_optics_come_back_with_all_their_columns(two_sessions, tmp_path):
    given = read_star(two_sessions)["optics"]
    p = read_particles(two_sessions)
    assert p.optics_group.tolist() == [2, 1, 2]
    assert p.ctf_phase_flipped.tolist() == [True, False, True]
    write_particles(tmp_path / "out.star", p)
    blocks = read_star(tmp_path / "out.star")
    optics = blocks["optics"]
    assert len(optics) == 2                                     # not merged by (V, Cs, Q0)
    assert set(given.columns) <= set(optics.columns)
    for col in given.columns:
        assert list(optics[col]) == list(given[col]), col
    assert list(optics["rlnMicrographOriginalPixelSize"]) == [0.5, 0.5]   # binned x2: kept
    assert list(blocks["particles"]["rlnOpticsGroup"]) == [2, 1, 2]
    q = read_particles(tmp_path / "out.star")
    assert q.ctf_phase_flipped.tolist() == [True, False, True]
    # a subset keeps every group's row (RELION's star_handler does too) and its own groups
    write_particles(tmp_path / "one.star", p.take(np.array([1])))
    one = read_star(tmp_path / "one.star")
    assert list(one["optics"]["rlnOpticsGroupName"]) == ["sessionA", "sessionB"]
    assert list(one["particles"]["rlnOpticsGroup"]) == [1]


def test_a_group_whose_particles_disagree_is_refused(two_sessions, tmp_path):
    from cryoalign.errors import InputError
    from cryoalign.types import CTFParams
    p = read_particles(two_sessions)
    volts = np.array([300.0, 300.0, 200.0])                  # particles 1 and 3 share group 2
    p = p.replace(ctf=CTFParams(**{**p.ctf.__dict__, "voltage_kv": volts}))
    with pytest.raises(InputError, match="optics group 2.*rlnVoltage"):
        write_particles(tmp_path / "bad.star", p)


def test_relion30_star_without_optics_table_still_works(tmp_path):
    write_stack(tmp_path / "s.mrcs", np.zeros((2, 16, 16), np.float32), 1.5)
    (tmp_path / "p30.star").write_text(
        "data_\n\nloop_\n_rlnImageName #1\n_rlnDefocusU #2\n_rlnDefocusV #3\n_rlnVoltage #4\n"
        "_rlnSphericalAberration #5\n_rlnAmplitudeContrast #6\n_rlnOriginX #7\n_rlnOriginY #8\n"
        "1@s.mrcs 10000 10000 300 2.7 0.1 1.0 -2.0\n2@s.mrcs 12000 12000 200 2.7 0.1 0 0\n")
    p = read_particles(tmp_path / "p30.star")
    assert p.optics is None and p.optics_group is None and p.ctf_phase_flipped is None
    write_particles(tmp_path / "out.star", p)
    optics = read_star(tmp_path / "out.star")["optics"]
    assert list(optics["rlnVoltage"]) == [300, 200]
    assert list(optics["rlnMicrographOriginalPixelSize"]) == [1.5, 1.5]  # nothing else known
    assert "rlnCtfDataArePhaseFlipped" not in optics
    q = read_particles(tmp_path / "out.star")
    np.testing.assert_allclose(q.origins_angstrom, [[1.5, -3.0], [0.0, 0.0]])
    # the user's --phase-flipped on a 3.0 file: flagged, written per group
    write_particles(tmp_path / "flag.star", p.with_ctf_flags(phase_flipped=True))
    assert list(read_star(tmp_path / "flag.star")["optics"]["rlnCtfDataArePhaseFlipped"]) == [1, 1]


STALE = {"rlnMaxValueProbDistribution": 0.9, "rlnNrOfSignificantSamples": 3,
         "rlnLogLikeliContribution": 1.2e5, "rlnNormCorrection": 0.8, "rlnClassNumber": 4,
         "rlnOriginXPriorAngst": 1.5, "rlnOriginYPriorAngst": -1.5, "rlnAngleTiltPrior": 90.0,
         "rlnAnglePsiPrior": 12.0, "rlnAnglePsiFlipRatio": 0.5, "rlnAutopickFigureOfMerit": 2.5}
DROPPED = {"rlnMaxValueProbDistribution", "rlnNrOfSignificantSamples", "rlnLogLikeliContribution",
           "rlnNormCorrection", "rlnOriginXPriorAngst", "rlnOriginYPriorAngst"}


def _with_stale(p):
    return p.replace(extra=dict(p.extra, **{k: np.full(len(p), v) for k, v in STALE.items()}))


def test_stale_column_rule(two_sessions, tmp_path):
    p = _with_stale(read_particles(two_sessions))
    write_particles(tmp_path / "kept.star", p)                 # not refined poses: all unchanged
    kept = read_star(tmp_path / "kept.star")["particles"]
    for col, value in STALE.items():
        assert list(kept[col]) == [value] * 3, col
    write_particles(tmp_path / "refined.star", p, refined_columns=("rlnNormCorrection",))
    refined = read_star(tmp_path / "refined.star")["particles"]
    assert DROPPED - {"rlnNormCorrection"} == DROPPED - set(refined.columns)
    assert list(refined["rlnNormCorrection"]) == [0.8] * 3   # set by the refinement: kept
    assert list(refined["rlnClassNumber"]) == [1, 1, 1]
    for col in ("rlnAngleTiltPrior", "rlnAnglePsiPrior", "rlnAnglePsiFlipRatio",
                "rlnAutopickFigureOfMerit", "rlnMicrographName"):
        assert col in refined.columns, col


def test_refine_and_expand_apply_the_rule_where_it_belongs(small_spa_dataset, tmp_path):
    """refine's particles.star (top level and per iteration) drops the stale columns and sets
    rlnClassNumber 1; `expand` (not a refinement) writes them unchanged."""
    folder = small_spa_dataset(n=120, snr=0.5, seed=8, max_shift_px=1.5)
    p = read_particles(folder / "sim" / "particles.star")
    write_particles(tmp_path / "in.star", _with_stale(p), project=folder / "sim")
    assert cli(["refine", "--particles", str(tmp_path / "in.star"), "--reference",
                str(folder / "start.mrc"), "--out", str(tmp_path / "run"), "--diameter", "170",
                "--global-iterations", "0", "--max-iter", "1", "--threads", "2"]) == 0
    for star in (tmp_path / "run" / "particles.star",
                 tmp_path / "run" / "iterations" / "it_001" / "particles.star"):
        cols = read_star(star)["particles"]
        assert not DROPPED & set(cols.columns), star
        assert set(cols["rlnClassNumber"]) == {1}
        assert "rlnCryoalignScore" in cols and list(cols["rlnAngleTiltPrior"]) == [90.0] * len(p)
    assert cli(["expand", "--particles", str(tmp_path / "in.star"), "--sym", "C2",
                "--out", str(tmp_path / "expanded.star")]) == 0
    cols = read_star(tmp_path / "expanded.star")["particles"]
    for col, value in STALE.items():
        assert set(cols[col]) == {value}, col
