"""STAR wrappers: round trips, RELION 3.1 layout, string columns and errors."""

import subprocess

import numpy as np
import pandas as pd
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from cryoalign.io import InputError, read_star, write_star

FAST = settings(max_examples=15, deadline=None)
# Values must not start with "_" (a STAR label) or "#"; RELION writes unquoted names.
names = st.builds(lambda a, b: a + b, st.sampled_from("abcxyz0123456789"),
                  st.text("abcxyz0123456789_./@", max_size=12))


@st.composite
def tables(draw):
    n = draw(st.integers(1, 6))
    df = {"rlnImageName": draw(st.lists(names, min_size=n, max_size=n)),
          "rlnAngleRot": draw(st.lists(st.floats(-360, 360), min_size=n, max_size=n)),
          "rlnClassNumber": draw(st.lists(st.integers(-5, 10**6), min_size=n, max_size=n))}
    return pd.DataFrame(df)


@FAST
@given(a=tables(), b=tables())
def test_round_trip(tmp_path_factory, a, b):
    path = tmp_path_factory.mktemp("s") / "t.star"
    write_star(path, {"optics": a, "particles": b})
    back = read_star(path)
    assert list(back) == ["optics", "particles"]
    for want, got in ((a, back["optics"]), (b, back["particles"])):
        assert list(got.columns) == list(want.columns)
        assert got["rlnImageName"].tolist() == want["rlnImageName"].tolist()
        np.testing.assert_allclose(got["rlnAngleRot"], want["rlnAngleRot"], rtol=1e-11,
                                   atol=1e-9)
        assert got["rlnClassNumber"].tolist() == want["rlnClassNumber"].tolist()


def test_version_line_first(tmp_path):
    path = tmp_path / "t.star"
    write_star(path, {"optics": pd.DataFrame({"rlnOpticsGroup": [1]}),
                      "particles": pd.DataFrame({"rlnOpticsGroup": [1, 1]})})
    lines = path.read_text().splitlines()
    assert lines[0] == "# version 30001"
    first_data = next(i for i, s in enumerate(lines) if s.startswith("data_"))
    assert lines[first_data] == "data_optics"
    assert lines.count("# version 30001") == 2
    assert [p.name for p in tmp_path.iterdir()] == ["t.star"]  # no temp file left


def test_single_block_and_simple_block_are_dicts(tmp_path):
    path = tmp_path / "one.star"
    path.write_text("data_\n\nloop_\n_rlnImageName #1\n_rlnMicrographName #2\n"
                    "1@a.mrcs 0001\n2@a.mrcs 0002\n\n"
                    "data_general\n\n_rlnTomoSize 12\n_rlnTomoName tomo1\n")
    blocks = read_star(path)
    assert set(blocks) == {"", "general"}
    assert blocks[""]["rlnMicrographName"].tolist() == ["0001", "0002"]  # kept as text
    assert blocks["general"]["rlnTomoSize"].tolist() == [12]


@pytest.mark.parametrize("text", [None, "just some text\nno blocks here\n",
                                  "data_x\nloop_\n_rlnA #1\n1 2 3\n"])
def test_errors_name_file(tmp_path, text):
    path = tmp_path / "broken.star"
    if text is not None:
        path.write_text(text)
    with pytest.raises(InputError, match=r"broken\.star: file: expected"):
        read_star(path)


@pytest.mark.relion
def test_relion_reads_write_star(tmp_path):
    df = pd.DataFrame({"rlnImageName": ["1@a.mrcs", "2@a.mrcs"], "rlnAngleRot": [12.5, -3.0]})
    write_star(tmp_path / "t.star", {"particles": df})
    out = subprocess.run(["relion_star_printtable", "t.star", "data_particles", "rlnImageName",
                          "rlnAngleRot"], cwd=tmp_path, check=True, capture_output=True,
                         text=True, timeout=60).stdout.split()
    assert out == ["1@a.mrcs", "12.5", "2@a.mrcs", "-3"]
