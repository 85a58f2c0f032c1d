"""MRC maps and stacks: round trips, headers, atomic writes and every input error."""

import os
import subprocess

import mrcfile
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from cryoalign.io import InputError, open_stack, read_images, read_map, write_map, write_stack
from cryoalign.io import mrc as mrc_module
from cryoalign.io.mrc import contiguous_runs

FAST = settings(max_examples=15, deadline=None)
finite32 = st.floats(-1e6, 1e6, allow_nan=False, width=32)


def _raw_mrc(path, data, voxel=1.0):
    """Write an MRC with mrcfile directly (bypassing the code under test)."""
    with mrcfile.new(path, overwrite=True) as m:
        m.set_data(np.asarray(data, dtype=np.float32))
        m.voxel_size = voxel


@FAST
@given(half=st.integers(1, 6), voxel=st.floats(0.1, 20.0), data=st.data())
def test_map_round_trip(tmp_path_factory, half, voxel, data):
    d = 2 * half
    vol = data.draw(hnp.arrays(np.float32, (d, d, d), elements=finite32))
    path = tmp_path_factory.mktemp("m") / "map.mrc"
    write_map(path, vol, voxel)
    back, vs = read_map(path)
    assert back.dtype == np.float32 and back.shape == (d, d, d)
    np.testing.assert_array_equal(back, vol)
    assert vs == pytest.approx(voxel, rel=1e-6)


def test_write_map_header(tmp_path):
    path = tmp_path / "v.mrc"
    write_map(path, np.arange(64, dtype=np.float64).reshape(4, 4, 4), 1.25)
    with mrcfile.open(path) as m:
        assert m.header.mode == 2 and m.header.ispg == 1
        assert float(m.voxel_size.x) == pytest.approx(1.25)
        assert m.data[1, 2, 3] == 1 * 16 + 2 * 4 + 3  # [z, y, x] order kept


def test_header_statistics_equal_numpy_and_mrcfile_s(tmp_path):
    # an offset mean and more than one statistics chunk: sums must not lose the spread
    stack = (np.random.default_rng(3).standard_normal((40, 64, 64)) * 0.01 + 1e3).astype(np.float32)
    write_stack(tmp_path / "s.mrcs", stack, 1.0)
    with mrcfile.open(tmp_path / "s.mrcs", mode="r+") as m:
        ours = [float(getattr(m.header, f)) for f in ("dmin", "dmax", "dmean", "rms")]
        m.update_header_stats()                     # mrcfile's own computation
        theirs = [float(getattr(m.header, f)) for f in ("dmin", "dmax", "dmean", "rms")]
    x = stack.astype(np.float64)
    assert ours == pytest.approx([x.min(), x.max(), x.mean(), x.std()], rel=1e-4)   # float32 sums
    assert ours == pytest.approx(theirs, rel=1e-4)


def test_zero_voxel_size_is_returned(tmp_path):
    _raw_mrc(tmp_path / "z.mrc", np.zeros((4, 4, 4)), voxel=0.0)
    assert read_map(tmp_path / "z.mrc")[1] == 0.0


def test_read_map_applies_axis_order(tmp_path):
    a = np.random.default_rng(0).random((4, 4, 4)).astype(np.float32)
    path = tmp_path / "perm.mrc"
    _raw_mrc(path, a)
    with mrcfile.open(path, mode="r+") as m:  # file axes (slow..fast) = (x, y, z)
        m.header.mapc, m.header.mapr, m.header.maps = 3, 2, 1
    vol, _ = read_map(path)
    np.testing.assert_array_equal(vol, a.transpose(2, 1, 0))


def test_atomic_write_replaces_and_leaves_no_temp(tmp_path, monkeypatch):
    path = tmp_path / "v.mrc"
    write_map(path, np.zeros((4, 4, 4)), 1.0)
    write_map(path, np.ones((4, 4, 4)), 2.0)
    assert read_map(path)[0].max() == 1.0
    assert os.listdir(tmp_path) == ["v.mrc"]

    def boom(*a, **k):
        raise RuntimeError("disk full")
    monkeypatch.setattr(mrc_module.mrcfile, "new_mmap", boom)
    with pytest.raises(RuntimeError):
        write_map(path, np.full((4, 4, 4), 7.0), 1.0)
    assert read_map(path)[0].max() == 1.0 and os.listdir(tmp_path) == ["v.mrc"]


@pytest.mark.filterwarnings("ignore:Data array contains NaN")
@pytest.mark.parametrize("make, field", [
    (lambda p: None, "not found"),
    (lambda p: p.write_bytes(b"hello" * 10), "MRC"),
    (lambda p: _raw_mrc(p, np.zeros((2, 4, 4))), "cubic"),
    (lambda p: _raw_mrc(p, np.zeros((5, 5, 5))), "even box"),
    (lambda p: _raw_mrc(p, np.zeros((4, 4))), "3D"),
    (lambda p: _raw_mrc(p, np.full((4, 4, 4), np.nan)), "finite"),
])
def test_read_map_errors(tmp_path, make, field):
    path = tmp_path / "bad.mrc"
    make(path)
    with pytest.raises(InputError, match=field) as e:
        read_map(path)
    assert "bad.mrc" in str(e.value)


def test_truncated_map(tmp_path):
    path = tmp_path / "trunc.mrc"
    _raw_mrc(path, np.zeros((8, 8, 8)))
    path.write_bytes(path.read_bytes()[:-100])
    with pytest.raises(InputError, match=r"trunc\.mrc: file size vs header: expected 3072 bytes"):
        read_map(path)
    with pytest.raises(InputError, match="trunc.mrc"):
        open_stack(path)


def test_stack_round_trip_and_header(tmp_path):
    rng = np.random.default_rng(1)
    stack = rng.standard_normal((7, 6, 6)).astype(np.float32)
    path = tmp_path / "s.mrcs"
    write_stack(path, stack, 1.7)
    with mrcfile.open(path) as m:
        assert m.header.ispg == 0 and m.header.mode == 2
        assert float(m.voxel_size.x) == pytest.approx(1.7)
    with open_stack(path) as s:
        assert s.shape == (7, 6, 6) and len(s) == 7
        assert not s.data.flags.writeable
        np.testing.assert_array_equal(s[2:4], stack[2:4])
    order = [5, 6, 0, 1, 2, 2, 4]
    np.testing.assert_array_equal(read_images(path, order), stack[order])


def test_single_image_stack_is_3d(tmp_path):
    path = tmp_path / "one.mrcs"
    write_stack(path, np.ones((1, 4, 4)), 1.0)
    with open_stack(path) as s:
        assert s.shape == (1, 4, 4)


def test_stack_index_past_end(tmp_path):
    path = tmp_path / "s.mrcs"
    write_stack(path, np.zeros((3, 4, 4)), 1.0)
    with pytest.raises(InputError, match=r"s\.mrcs: image index: .*stack length 3.*got 3"):
        read_images(path, [0, 3])


def test_write_stack_rejects_bad_input(tmp_path):
    with pytest.raises(InputError, match=r"\.mrcs"):
        write_stack(tmp_path / "s.mrc", np.zeros((2, 4, 4)), 1.0)
    with pytest.raises(InputError, match="write_map"):
        write_stack(tmp_path / "s.mrcs", np.zeros((2, 4, 4, 4)), 1.0)


@given(st.sets(st.integers(0, 60), max_size=30))
def test_contiguous_runs_cover_exactly(values):
    idx = np.array(sorted(values), dtype=np.int64)
    runs = contiguous_runs(idx)
    covered = [i for a, b in runs for i in range(a, b)]
    assert covered == idx.tolist()
    assert all(b2 > b1 for (_, b1), (a2, b2) in zip(runs, runs[1:]))
    assert all(a2 > b1 for (_, b1), (a2, _) in zip(runs, runs[1:]))  # maximal runs


@pytest.mark.relion
def test_relion_reads_our_stack(tmp_path):
    stack = np.random.default_rng(2).standard_normal((3, 8, 8)).astype(np.float32)
    write_stack(tmp_path / "in.mrcs", stack, 1.3)
    subprocess.run(["relion_image_handler", "--i", "in.mrcs", "--o", "out.mrcs",
                    "--multiply_constant", "2"], cwd=tmp_path, check=True,
                   capture_output=True, timeout=60)
    out = read_images(tmp_path / "out.mrcs", [0, 1, 2])
    np.testing.assert_allclose(out, 2 * stack, rtol=1e-6)
    with open_stack(tmp_path / "out.mrcs") as s:
        assert s.voxel_size_angstrom == pytest.approx(1.3, rel=1e-4)


def test_pieces_in_any_order_and_updated_blocks_make_the_whole_stack(tmp_path, rng):
    from cryoalign.io.mrc import float32_pieces
    stack = rng.standard_normal((37, 16, 16)).astype(np.float32)
    with float32_pieces(tmp_path / "p.mrcs", stack.shape, 1.5, stack=True) as pieces:
        for start in (20, 0, 9):                    # out of order, unequal pieces
            stop = {20: 37, 0: 9, 9: 20}[start]
            pieces.write(start, stack[start:stop])
        assert not (tmp_path / "p.mrcs").exists()   # nothing at the path until it is whole
        pieces.update_blocks(lambda i, values: values.__imul__(np.float32(i + 2)), 1000, threads=2)
    expected = stack.reshape(-1).copy()
    for i in range(0, expected.size, 1000):
        expected[i:i + 1000] *= np.float32(i // 1000 + 2)
    with mrcfile.open(tmp_path / "p.mrcs") as m:
        np.testing.assert_array_equal(m.data, expected.reshape(stack.shape))
        assert m.header.ispg == 0 and float(m.voxel_size.x) == pytest.approx(1.5)
        ours = [float(getattr(m.header, f)) for f in ("dmin", "dmax", "dmean", "rms")]
    x = expected.astype(np.float64)
    assert ours == pytest.approx([x.min(), x.max(), x.mean(), x.std()], rel=1e-5)


def test_pieces_left_incomplete_or_failing_leave_nothing(tmp_path, rng):
    from cryoalign.io.mrc import float32_pieces
    stack = rng.standard_normal((6, 8, 8)).astype(np.float32)
    with pytest.raises(ValueError, match="not every item"):
        with float32_pieces(tmp_path / "a.mrcs", stack.shape, 1.0, stack=True) as pieces:
            pieces.write(0, stack[:4])
    with pytest.raises(ValueError, match="outside"):
        with float32_pieces(tmp_path / "b.mrcs", stack.shape, 1.0, stack=True) as pieces:
            pieces.write(4, stack[:4])
    write_stack(tmp_path / "c.mrcs", stack, 1.0)
    before = (tmp_path / "c.mrcs").read_bytes()
    with pytest.raises(RuntimeError):
        with float32_pieces(tmp_path / "c.mrcs", stack.shape, 1.0, stack=True) as pieces:
            pieces.write(0, 2 * stack)
            raise RuntimeError("interrupted")
    assert (tmp_path / "c.mrcs").read_bytes() == before
    assert sorted(f.name for f in tmp_path.iterdir()) == ["c.mrcs"]
