"""Fuzz tests of the MRC and STAR readers (hypothesis): valid data round-trips, corrupt
data reads as valid data or raises InputError, never another exception and never a hang.

Round trips of maps, STAR tables and particle sets are also in test_io_mrc.py,
test_io_star.py and test_io_relion.py; these add stacks, and the corruptions.
"""

from __future__ import annotations

import struct
import warnings

import numpy as np
import pandas as pd
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from cryoalign.io import InputError
from cryoalign.io.mrc import open_stack, read_from_stack, read_map, write_map, write_stack
from cryoalign.io.relion import check_particle_files, read_particles, write_particles
from cryoalign.io.star import read_star, write_star
from cryoalign.types import CTFParams, ParticleSet

# 50 examples, each given 2 s (a hang or a pathological slowdown fails the test)
FUZZ = settings(max_examples=50, deadline=2000,
                suppress_health_check=[HealthCheck.function_scoped_fixture,
                                       HealthCheck.too_slow])
pytestmark = pytest.mark.filterwarnings("ignore::RuntimeWarning")

finite32 = st.floats(-1e6, 1e6, allow_nan=False, width=32)


# ---------------------------------------------------------------------- round trips


@FUZZ
@given(n=st.integers(1, 5), half=st.integers(1, 6), voxel=st.floats(0.1, 20.0), data=st.data())
def test_stack_round_trip(tmp_path_factory, n, half, voxel, data):
    d = 2 * half
    images = data.draw(hnp.arrays(np.float32, (n, d, d), elements=finite32))
    path = tmp_path_factory.mktemp("s") / "s.mrcs"
    write_stack(path, images, voxel)
    with open_stack(path) as s:
        assert s.shape == (n, d, d) and s.voxel_size_angstrom == pytest.approx(voxel, rel=1e-6)
        order = data.draw(st.lists(st.integers(0, n - 1), min_size=1, max_size=8))
        np.testing.assert_array_equal(read_from_stack(s, order), images[order])


text_values = st.text("abcXYZ0123456789_./@-+:", min_size=1, max_size=10).filter(
    lambda t: t[0] not in "_#" and t not in ("loop_", "stop_") and not t.startswith("data_")
    and not _looks_numeric(t))


def _looks_numeric(t: str) -> bool:
    try:
        float(t)
        return True
    except ValueError:
        return t.lower() in ("nan", "inf", "-inf", "+inf")


@st.composite
def star_blocks(draw):
    blocks = {}
    for b in range(draw(st.integers(1, 3))):
        n = draw(st.integers(1, 5))
        cols = {}
        for c in range(draw(st.integers(1, 4))):
            kind = draw(st.sampled_from(["float", "int", "text"]))
            elements = {"float": st.floats(-1e9, 1e9, allow_nan=False),
                        "int": st.integers(-10**9, 10**9), "text": text_values}[kind]
            cols[f"rlnCol{kind.title()}{c}"] = draw(st.lists(elements, min_size=n, max_size=n))
        blocks[f"block{b}"] = pd.DataFrame(cols)
    return blocks


@FUZZ
@given(blocks=star_blocks())
def test_star_round_trip(tmp_path_factory, blocks):
    path = tmp_path_factory.mktemp("t") / "t.star"
    text_columns = [c for df in blocks.values() for c in df.columns if "Text" in c]
    write_star(path, blocks)
    back = read_star(path, parse_as_string=text_columns)
    assert list(back) == list(blocks)
    for name, want in blocks.items():
        got = back[name]
        assert list(got.columns) == list(want.columns)
        for c in want.columns:
            if "Float" in c:
                np.testing.assert_allclose(got[c].astype(float), want[c], rtol=1e-11, atol=1e-300)
            else:
                assert got[c].tolist() == want[c].tolist(), c


# ---------------------------------------------------------------------- corruptions


def _valid_map_bytes(tmp_path) -> bytes:
    vol = np.random.default_rng(0).standard_normal((8, 8, 8)).astype(np.float32)
    write_map(tmp_path / "valid.mrc", vol, 2.0)
    return (tmp_path / "valid.mrc").read_bytes()


# interesting values for a 32-bit header word (dimensions, mode, NSYMBT, axis order, ...)
WORDS = st.sampled_from([0, 1, 2, 3, 4, 6, 7, 8, 16, 1024, -1, -8, 2**31 - 1, -2**31,
                         2**20, 12])
mutation = st.one_of(
    st.tuples(st.just("truncate"), st.integers(0, 3072)),
    st.tuples(st.just("byte"), st.integers(0, 3071), st.integers(0, 255)),
    st.tuples(st.just("word"), st.integers(0, 255), WORDS),
    st.tuples(st.just("float"), st.sampled_from([10, 11, 12, 19, 20, 21]),   # cell, origin
              st.sampled_from([0.0, -1.0, np.nan, np.inf, 1e30])),
    st.tuples(st.just("append"), st.integers(1, 5000)),
)


def corrupt_bytes(raw: bytes, mutations) -> bytes:
    b = bytearray(raw)
    for m in mutations:
        if m[0] == "truncate":
            b = b[:min(m[1], len(b))]
        elif m[0] == "byte" and m[1] < len(b):
            b[m[1]] = m[2]
        elif m[0] == "word" and 4 * m[1] + 4 <= len(b):
            struct.pack_into("<i", b, 4 * m[1], m[2])
        elif m[0] == "float" and 4 * m[1] + 4 <= len(b):
            struct.pack_into("<f", b, 4 * m[1], m[2])
        elif m[0] == "append":
            b += b"\x01" * m[1]
    return bytes(b)


@FUZZ
@given(mutations=st.lists(mutation, min_size=1, max_size=4))
def test_corrupt_mrc_gives_input_error_or_valid_data(tmp_path, mutations):
    path = tmp_path / "corrupt.mrc"
    path.write_bytes(corrupt_bytes(_valid_map_bytes(tmp_path), mutations))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        try:
            vol, voxel = read_map(path)
        except InputError as e:
            assert "corrupt.mrc" in str(e)
        else:                                             # the corruption left a valid map
            d = vol.shape[0]
            assert vol.shape == (d, d, d) and d % 2 == 0 and np.isfinite(vol).all()
            assert np.isfinite(voxel) and voxel >= 0
        try:
            with open_stack(path) as s:
                images = read_from_stack(s, range(len(s)))
        except InputError as e:
            assert "corrupt.mrc" in str(e)
        else:
            assert images.ndim == 3 and images.shape[1] == images.shape[2]


@pytest.fixture
def dataset(tmp_path):
    """A valid 3-particle STAR file (RELION 3.1) with its 8-px stack."""
    n, d = 3, 8
    stack = np.random.default_rng(1).standard_normal((n, d, d)).astype(np.float32)
    write_stack(tmp_path / "s.mrcs", stack, 2.0)
    ctf = CTFParams(defocus_u_angstrom=np.full(n, 15000.0), defocus_v_angstrom=np.full(n, 14000.0),
                    defocus_angle_deg=np.full(n, 10.0), voltage_kv=np.full(n, 300.0),
                    cs_mm=np.full(n, 2.7), amplitude_contrast=np.full(n, 0.1),
                    phase_shift_deg=np.zeros(n), bfactor_angstrom2=np.zeros(n), scale=np.ones(n))
    particles = ParticleSet(image_names=tuple(f"{i + 1:06d}@s.mrcs" for i in range(n)),
                            euler_deg=np.array([[10.0, 20.0, 30.0], [-50.0, 90.0, 100.0],
                                                [170.0, 179.0, -170.0]]),
                            origins_angstrom=np.array([[1.0, -2.0], [0.0, 0.5], [3.0, 3.0]]),
                            ctf=ctf, pixel_size_angstrom=2.0, box_size=d, dimensionality=2,
                            root=str(tmp_path), random_subset=np.array([1, 2, 1]))
    write_particles(tmp_path / "p.star", particles)
    return tmp_path / "p.star", particles


STAR_NOISE = st.sampled_from(list("_#@ \n\t\"'x1-.eE") + ["nan", "inf", "data_", "loop_",
                                                             "_rlnImageName", "999@s.mrcs",
                                                             "\x00", "é"])
star_mutation = st.one_of(
    st.tuples(st.just("truncate"), st.integers(0, 3000)),
    st.tuples(st.just("replace"), st.integers(0, 3000), STAR_NOISE),
    st.tuples(st.just("insert"), st.integers(0, 3000), STAR_NOISE),
    st.tuples(st.just("drop_line"), st.integers(0, 60)),
    st.tuples(st.just("swap_lines"), st.integers(0, 60), st.integers(0, 60)),
)


def corrupt_text(text: str, mutations) -> str:
    for m in mutations:
        if m[0] == "truncate":
            text = text[:m[1]]
        elif m[0] == "replace" and text:
            i = m[1] % len(text)
            text = text[:i] + m[2] + text[i + 1:]
        elif m[0] == "insert":
            i = m[1] % (len(text) + 1)
            text = text[:i] + m[2] + text[i:]
        else:
            lines = text.split("\n")
            if m[0] == "drop_line" and lines:
                del lines[m[1] % len(lines)]
            elif m[0] == "swap_lines" and lines:
                a, b = m[1] % len(lines), m[2] % len(lines)
                lines[a], lines[b] = lines[b], lines[a]
            text = "\n".join(lines)
    return text


def test_valid_particle_star_reads(dataset):
    star, particles = dataset
    back = read_particles(star)
    np.testing.assert_allclose(back.euler_deg, particles.euler_deg)
    check_particle_files(back)


@FUZZ
@given(mutations=st.lists(star_mutation, min_size=1, max_size=4))
def test_corrupt_star_gives_input_error_or_valid_particles(dataset, mutations):
    star, _ = dataset
    bad = star.with_name("corrupt.star")
    bad.write_bytes(corrupt_text(star.read_text(), mutations).encode("utf-8", "replace"))
    try:
        p = read_particles(bad)
        check_particle_files(p)
    except InputError as e:      # names the STAR, the stack, or the image name that points nowhere
        assert any(name in str(e) for name in ("corrupt.star", "s.mrcs", "rlnImageName")), str(e)
    else:                                                 # still a valid table
        assert len(p) >= 1 and np.isfinite(p.euler_deg).all()
        assert p.box_size > 0 and p.pixel_size_angstrom > 0


@FUZZ
@given(mutations=st.lists(star_mutation, min_size=1, max_size=4))
def test_corrupt_star_text_gives_input_error_or_blocks(tmp_path, mutations):
    good = tmp_path / "good.star"
    write_star(good, {"optics": pd.DataFrame({"rlnVoltage": [300.0], "rlnOpticsGroup": [1]}),
                      "particles": pd.DataFrame({"rlnImageName": ["1@a.mrcs", "2@a.mrcs"],
                                                 "rlnAngleRot": [1.5, -2.0]})})
    bad = tmp_path / "corrupt.star"
    bad.write_bytes(corrupt_text(good.read_text(), mutations).encode("utf-8", "replace"))
    try:
        blocks = read_star(bad)
    except InputError as e:
        assert "corrupt.star" in str(e)
    else:
        assert blocks and all(isinstance(df, pd.DataFrame) for df in blocks.values())
