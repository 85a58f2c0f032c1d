"""``cryoalign hand`` and cryoalign.align.map_alignment: the rotation between a map and a
rotated (shifted, mirrored) copy made here with scipy, independently of the module."""

from __future__ import annotations

import json

import mrcfile
import numpy as np
import pytest
from scipy.ndimage import map_coordinates
from scipy.spatial.transform import Rotation

from cryoalign.align.map_alignment import align_maps, mirror_z
from cryoalign.cli.main import main as cli
from cryoalign.io.mrc import write_map

SHIFT = np.array([2.0, -3.0, 1.0])      # (x, y, z) pixels


def geodesic_deg(A, B) -> float:
    return float(np.rad2deg(Rotation.from_matrix(A.T @ B).magnitude()))


def rotated_copy(volume, R, shift):
    """``out(r) = volume(R.T (r - shift))`` about index D//2, r = (x, y, z): the map turned
    by the pose R (docs/conventions.md), then moved by ``shift``."""
    d = volume.shape[0]
    g = np.arange(d) - d // 2
    z, y, x = np.meshgrid(g, g, g, indexing="ij")
    r = np.stack([x.ravel(), y.ravel(), z.ravel()]) - np.asarray(shift, float)[:, None]
    src = R.T @ r
    return map_coordinates(volume, src[::-1] + d // 2, order=3).reshape(volume.shape)


def ncc(a, b) -> float:
    return float(np.corrcoef(np.ravel(a), np.ravel(b))[0, 1])


@pytest.fixture(scope="module")
def truth():
    return Rotation.random(random_state=3).as_matrix()


def test_mirror_is_z_flip_about_the_centre():
    d = 16
    v = np.zeros((d, d, d))
    v[d // 2 + 5, d // 2 + 1, d // 2 - 2] = 1.0              # (x, y, z) = (-2, 1, 5)
    m = mirror_z(v)
    assert m[d // 2 - 5, d // 2 + 1, d // 2 - 2] == 1.0 and m.sum() == 1.0
    w = np.random.default_rng(0).normal(size=(d, d, d))
    np.testing.assert_array_equal(mirror_z(mirror_z(w)), w)
    np.testing.assert_array_equal(mirror_z(w)[d // 2], w[d // 2])   # the centre plane stays


def test_align_recovers_rotation_and_shift(cftr_map, truth):
    v, px = cftr_map
    ref = rotated_copy(v, truth, SHIFT)
    res = align_maps(v, ref, px)
    err = geodesic_deg(res.rotation, truth)
    print(f"rotation error {err:.2f} deg, shift {res.shift_px}, NCC {res.correlation:.4f}")
    assert res.correlation > 0.95
    assert err < 3.0
    np.testing.assert_allclose(res.shift_px, SHIFT, atol=0.75)


def test_cli_flips_mirrored_map_and_writes_it(cftr_map, truth, tmp_path, capsys):
    v, px = cftr_map
    ref = rotated_copy(v, truth, SHIFT)
    write_map(tmp_path / "ref.mrc", ref, px)
    write_map(tmp_path / "map.mrc", mirror_z(v), px)              # wrong hand
    out, js = tmp_path / "flipped.mrc", tmp_path / "hand.json"
    assert cli(["hand", str(tmp_path / "map.mrc"), "--reference", str(tmp_path / "ref.mrc"),
                "--out", str(out), "--json", str(js)]) == 0
    assert "verdict: flipped" in capsys.readouterr().out
    summary = json.loads(js.read_text())
    print(summary)
    assert summary["verdict"] == "flipped"
    assert summary["correlation_flipped"] > 0.95
    assert summary["correlation_flipped"] - summary["correlation_original"] > 0.05
    from cryoalign.geometry.rotations import euler_to_matrix
    assert geodesic_deg(euler_to_matrix(summary["rotation_euler_deg"]), truth) < 3.0
    with mrcfile.open(out) as m:
        assert m.voxel_size.x == pytest.approx(px, rel=1e-5)
        flipped = np.array(m.data)
    assert ncc(flipped, ref) > 0.95


def test_bad_input_exits_2_naming_the_file(tmp_path, capsys):
    write_map(tmp_path / "a.mrc", np.zeros((16, 16, 16), np.float32), 3.0)
    write_map(tmp_path / "b.mrc", np.zeros((20, 20, 20), np.float32), 3.0)
    assert cli(["hand", str(tmp_path / "a.mrc"), "--reference", str(tmp_path / "b.mrc")]) == 2
    assert "b.mrc" in capsys.readouterr().err
    assert cli(["hand", str(tmp_path / "missing.mrc"), "--reference", str(tmp_path / "a.mrc")]) == 2
    assert "missing.mrc" in capsys.readouterr().err
