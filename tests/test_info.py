"""cryoalign info and the global --quiet / --verbose options."""

from __future__ import annotations

import json

import mrcfile
import numpy as np
import pytest

from cryoalign.cli.main import main as cli
from cryoalign.io.mrc import write_map


def info_json(path, capsys) -> dict:
    assert cli(["info", "--json", str(path)]) == 0
    return json.loads(capsys.readouterr().out)


def test_info_on_a_map_reports_its_shape_voxel_size_and_statistics(tmp_path, capsys):
    data = np.random.default_rng(1).normal(2.0, 3.0, (20, 24, 28)).astype(np.float32)
    path = tmp_path / "m.mrc"
    with mrcfile.new(path) as m:
        m.set_data(data)
        m.voxel_size = 1.75
        m.header.ispg = 1
        m.update_header_stats()
    s = info_json(path, capsys)
    assert s["shape_zyx"] == [20, 24, 28] and s["nx_ny_nz"] == [28, 24, 20]
    assert s["voxel_size_angstrom"] == [1.75, 1.75, 1.75] and s["mode"] == 2
    assert s["min"] == pytest.approx(float(data.min())) and s["max"] == pytest.approx(float(data.max()))
    assert s["mean"] == pytest.approx(float(data.mean()), rel=1e-5)
    assert s["std"] == pytest.approx(float(data.std()), rel=1e-5)
    assert s["layout"] == "volume" and s["oddities"] == []
    assert cli(["info", str(path)]) == 0
    text = capsys.readouterr().out
    assert "(20, 24, 28)" in text and "1.75, 1.75, 1.75 Å" in text and "no header oddities" in text


def test_info_names_header_oddities(tmp_path, capsys):
    path = tmp_path / "odd.mrc"
    data = np.zeros((8, 8, 8), np.float32)
    data[0, 0, 0] = np.nan
    data[1] = 5.0
    with mrcfile.new(path) as m:
        m.set_data(data)
        m.voxel_size = (1.0, 1.0, 2.0)
        m.header.origin = (3.0, 0.0, 0.0)
        m.header.dmin, m.header.dmax, m.header.dmean, m.header.rms = 0.0, 99.0, 0.0, 1.0
    odd = " | ".join(info_json(path, capsys)["oddities"])
    assert "1 NaN/Inf values" in odd and "anisotropic voxel size" in odd
    assert "non-zero origin" in odd and "header statistics differ" in odd and "dmax 99" in odd


def test_info_on_a_particles_star(tmp_path, capsys, phantom_48):
    write_map(tmp_path / "m.mrc", phantom_48.astype(np.float32), 2.5)
    assert cli(["simulate", "spa", "--map", str(tmp_path / "m.mrc"), "--out", str(tmp_path / "s"),
                "--n", "7", "--snr", "0.5"]) == 0
    capsys.readouterr()
    s = info_json(tmp_path / "s" / "particles.star", capsys)
    blocks = {b["name"]: b for b in s["blocks"]}
    assert blocks["data_particles"]["rows"] == 7 and blocks["data_optics"]["rows"] == 1
    assert "rlnImageName" in blocks["data_particles"]["columns"]
    assert s["optics_groups"][0]["rlnImagePixelSize"] == 2.5
    assert s["optics_groups"][0]["rlnImageSize"] == 48
    p = s["particles"]
    assert (p["count"], p["box_size"], p["pixel_size_angstrom"], p["dimensionality"],
            p["image_files"]) == (7, 48, 2.5, 2, 1)
    assert cli(["info", str(tmp_path / "s" / "particles.star")]) == 0
    assert "particles: 7, 2D, box 48 px, 2.5 Å/px" in capsys.readouterr().out


def test_info_on_a_missing_file_exits_2(tmp_path, capsys):
    assert cli(["info", str(tmp_path / "nope.mrc")]) == 2
    assert "nope.mrc" in capsys.readouterr().err


def test_quiet_and_verbose(tmp_path, capsys, monkeypatch):
    import logging

    from cryoalign.cli import common
    write_map(tmp_path / "m.mrc", np.ones((4, 4, 4), np.float32), 1.0)
    assert cli(["--quiet", "info", str(tmp_path / "m.mrc")]) == 0
    assert common.QUIET and common.progress_disabled() is True
    assert cli(["info", str(tmp_path / "m.mrc"), "--verbose"]) == 0      # after the command too
    assert not common.QUIET and common.progress_disabled() is None
    logging.getLogger("cryoalign.refinement").info("a run.log line")
    assert "cryoalign: a run.log line" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        cli(["--quiet", "--verbose", "info", str(tmp_path / "m.mrc")])
    assert cli(["info", str(tmp_path / "m.mrc")]) == 0
    logging.getLogger("cryoalign.refinement").info("not shown")
    assert "not shown" not in capsys.readouterr().err


def test_quiet_is_accepted_after_a_sub_sub_command(tmp_path):
    from cryoalign.cli import common
    write_map(tmp_path / "m.mrc", np.ones((16, 16, 16), np.float32), 2.0)
    assert cli(["simulate", "spa", "--map", str(tmp_path / "m.mrc"), "--out", str(tmp_path / "s"),
                "--n", "2", "--no-ctf", "--quiet"]) == 0
    assert common.QUIET
    assert cli(["info", str(tmp_path / "m.mrc")]) == 0
    assert not common.QUIET
