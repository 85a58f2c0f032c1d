"""RELION particle tables <-> ParticleSet; STAR text is written by hand as RELION does."""

import os
import subprocess

import mrcfile
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from cryoalign.io import (
    InputError,
    load_particle_images,
    locate,
    read_particles,
    resolve_image_path,
    write_map,
    write_particles,
)
from cryoalign.types import CTFParams, ParticleSet

FAST = settings(max_examples=15, deadline=None)

OPTICS_31 = """
# version 30001

data_optics

loop_
_rlnOpticsGroupName #1
_rlnOpticsGroup #2
_rlnMicrographOriginalPixelSize #3
_rlnVoltage #4
_rlnSphericalAberration #5
_rlnAmplitudeContrast #6
_rlnImagePixelSize #7
_rlnImageSize #8
_rlnImageDimensionality #9
opticsGroup1            1     0.885000   300.000000     2.700000     0.100000     1.770000           16            2
opticsGroup2            2     0.885000   200.000000     2.000000     0.070000     {px2}           16            2
"""

PARTICLES_31 = """

# version 30001

data_particles

loop_
_rlnCoordinateX #1
_rlnCoordinateY #2
_rlnImageName #3
_rlnMicrographName #4
_rlnOpticsGroup #5
_rlnDefocusU #6
_rlnDefocusV #7
_rlnDefocusAngle #8
_rlnAngleRot #9
_rlnAngleTilt #10
_rlnAnglePsi #11
_rlnOriginXAngst #12
_rlnOriginYAngst #13
_rlnClassNumber #14
_rlnRandomSubset #15
  100.000000   200.000000 000001@Extract/job007/mic1.mrcs MotionCorr/mic1.mrc            1 10000.000000  9000.000000    45.000000    10.000000    20.000000    30.000000     1.770000    -3.540000            1            1
  110.000000   210.000000 000002@Extract/job007/mic1.mrcs MotionCorr/mic1.mrc            1 10100.000000  9100.000000    46.000000   -10.000000   {tilt}   {rot}     0.000000     0.885000            2            2
  120.000000   220.000000 000003@Extract/job007/mic1.mrcs MotionCorr/mic1.mrc            2 20000.000000 19000.000000     0.000000   179.000000    90.000000  -179.000000    -1.000000     2.000000            1            1
  130.000000   230.000000 000001@Extract/job007/mic2.mrcs MotionCorr/mic2.mrc            2 20100.000000 19100.000000     1.000000     0.000000     0.000000     0.000000     0.000000     0.000000            3            2
"""

STAR_30 = """
data_

loop_
_rlnImageName #1
_rlnMicrographName #2
_rlnVoltage #3
_rlnSphericalAberration #4
_rlnAmplitudeContrast #5
_rlnDefocusU #6
_rlnDefocusV #7
_rlnDefocusAngle #8
_rlnMagnification #9
_rlnDetectorPixelSize #10
_rlnAngleRot #11
_rlnAngleTilt #12
_rlnAnglePsi #13
_rlnOriginX #14
_rlnOriginY #15
_rlnClassNumber #16
000001@Particles/mic1.mrcs mic1.mrc   300.000000     2.700000     0.100000 15000.000000 14000.000000    10.000000 100000.000000    14.000000    12.000000    34.000000    56.000000     2.500000    -1.000000            4
000002@Particles/mic1.mrcs mic1.mrc   300.000000     2.700000     0.100000 15500.000000 15500.000000    20.000000 100000.000000    14.000000   -12.000000   134.000000   -56.000000     0.000000     3.000000            5
"""


def _stack(path, n, box=16, voxel=1.77, seed=0):
    """An (n, box, box) stack written with mrcfile directly; returns its data."""
    data = np.random.default_rng(seed).standard_normal((n, box, box)).astype(np.float32)
    os.makedirs(os.path.dirname(path), exist_ok=True)
    with mrcfile.new(path, overwrite=True) as m:
        m.set_data(data)
        m.set_image_stack()
        m.voxel_size = voxel
    return data


@pytest.fixture
def relion31(tmp_path):
    """A RELION 3.1 project: two optics groups, two stacks; returns (star, stacks)."""
    stacks = {k: _stack(str(tmp_path / f"Extract/job007/{k}.mrcs"), n, seed=n)
              for k, n in (("mic1", 3), ("mic2", 1))}
    star = tmp_path / "particles.star"
    star.write_text(OPTICS_31.format(px2="1.770000")
                    + PARTICLES_31.format(tilt="170.000000", rot="-350.000000"))
    return star, stacks


def _star31(tmp_path, px2="1.770000", tilt="170.000000", rot="-350.000000", drop=None):
    text = OPTICS_31.format(px2=px2) + PARTICLES_31.format(tilt=tilt, rot=rot)
    if drop:  # remove the label and its field in every particle row
        lines = text.split("\n")
        k = next(i for i, s in enumerate(lines) if s.startswith(f"_{drop} "))
        col = int(lines[k].split("#")[1]) - 1
        del lines[k]
        rows = [i for i, s in enumerate(lines) if s.startswith("  1")]
        for i in rows:
            fields = lines[i].split()
            del fields[col]
            lines[i] = " ".join(fields)
        text = "\n".join(lines)
    star = tmp_path / "bad.star"
    star.write_text(text)
    return star


def test_read_relion31_two_optics_groups(relion31, tmp_path):
    star, _ = relion31
    p = read_particles(star)
    assert len(p) == 4 and p.dimensionality == 2 and p.box_size == 16
    assert p.pixel_size_angstrom == pytest.approx(1.77)
    assert os.path.samefile(p.root, tmp_path)
    assert p.image_names[3] == "000001@Extract/job007/mic2.mrcs"
    np.testing.assert_allclose(p.ctf.voltage_kv, [300, 300, 200, 200])
    np.testing.assert_allclose(p.ctf.cs_mm, [2.7, 2.7, 2.0, 2.0])
    np.testing.assert_allclose(p.ctf.amplitude_contrast, [0.1, 0.1, 0.07, 0.07])
    np.testing.assert_allclose(p.ctf.defocus_u_angstrom, [10000, 10100, 20000, 20100])
    np.testing.assert_allclose(p.ctf.defocus_v_angstrom, [9000, 9100, 19000, 19100])
    np.testing.assert_allclose(p.ctf.defocus_angle_deg, [45, 46, 0, 1])
    np.testing.assert_array_equal(p.ctf.phase_shift_deg, 0)
    np.testing.assert_array_equal(p.ctf.bfactor_angstrom2, 0)
    np.testing.assert_array_equal(p.ctf.scale, 1)
    np.testing.assert_allclose(p.euler_deg[1], [-10, 170, -350])
    np.testing.assert_allclose(p.origins_angstrom[:, 1], [-3.54, 0.885, 2.0, 0.0])
    np.testing.assert_array_equal(p.optics_group, [1, 1, 2, 2])
    np.testing.assert_array_equal(p.random_subset, [1, 2, 1, 2])
    assert set(p.extra) == {"rlnCoordinateX", "rlnCoordinateY", "rlnMicrographName",
                            "rlnClassNumber"}
    np.testing.assert_array_equal(p.extra["rlnClassNumber"], [1, 2, 1, 3])
    assert list(p.extra["rlnMicrographName"])[3] == "MotionCorr/mic2.mrc"


def test_read_relion30_pixel_origins_converted(tmp_path):
    _stack(str(tmp_path / "Particles/mic1.mrcs"), 2, voxel=1.4)
    (tmp_path / "p30.star").write_text(STAR_30)
    p = read_particles(tmp_path / "p30.star")
    pixel = 14.0 * 1e4 / 100000.0  # rlnDetectorPixelSize [um] * 1e4 / rlnMagnification
    assert p.pixel_size_angstrom == pytest.approx(pixel)
    np.testing.assert_allclose(p.origins_angstrom, np.array([[2.5, -1.0], [0.0, 3.0]]) * pixel)
    np.testing.assert_allclose(p.euler_deg[0], [12, 34, 56])
    np.testing.assert_allclose(p.ctf.voltage_kv, [300, 300])
    np.testing.assert_allclose(p.ctf.defocus_v_angstrom, [14000, 15500])
    assert p.optics_group is None and p.random_subset is None
    assert set(p.extra) == {"rlnMicrographName", "rlnClassNumber"}
    assert p.box_size == 16  # no rlnImageSize in 3.0: from the stack header


def test_relion30_pixel_size_from_column_or_header(tmp_path):
    _stack(str(tmp_path / "s.mrcs"), 2, box=8, voxel=2.25)
    star = tmp_path / "p.star"
    star.write_text("data_\nloop_\n_rlnImageName #1\n_rlnPixelSize #2\n"
                    "1@s.mrcs 2.200000\n2@s.mrcs 2.200000\n")
    assert read_particles(star).pixel_size_angstrom == pytest.approx(2.2)
    star.write_text("data_images\nloop_\n_rlnImageName #1\n1@s.mrcs\n2@s.mrcs\n")
    p = read_particles(star)
    assert p.pixel_size_angstrom == pytest.approx(2.25) and p.box_size == 8
    # No defocus at all: defocus 0 ("no CTF information"), neutral defaults elsewhere.
    np.testing.assert_array_equal(p.ctf.defocus_u_angstrom, 0)
    np.testing.assert_array_equal(p.ctf.defocus_v_angstrom, 0)
    np.testing.assert_array_equal(p.ctf.scale, 1)
    np.testing.assert_array_equal(p.euler_deg, 0)
    np.testing.assert_array_equal(p.origins_angstrom, 0)


def test_missing_defocus_v_equals_u(tmp_path):
    _stack(str(tmp_path / "s.mrcs"), 1, box=8, voxel=1.0)
    star = tmp_path / "p.star"
    star.write_text("data_\nloop_\n_rlnImageName #1\n_rlnDefocusU #2\n_rlnVoltage #3\n"
                    "_rlnSphericalAberration #4\n_rlnAmplitudeContrast #5\n"
                    "1@s.mrcs 12345.0 300 2.7 0.1\n")
    p = read_particles(star)
    np.testing.assert_allclose(p.ctf.defocus_v_angstrom, [12345.0])


def _header_pixel(tmp_path, voxel):
    _stack(str(tmp_path / "s.mrcs"), 1, box=8, voxel=voxel)
    star = tmp_path / "p.star"
    star.write_text("data_\nloop_\n_rlnImageName #1\n1@s.mrcs\n")
    return star


def test_zero_header_pixel_without_column_is_an_error(tmp_path):
    with pytest.raises(InputError, match=r"p\.star: pixel size: .*s\.mrcs"):
        read_particles(_header_pixel(tmp_path, 0.0))


@pytest.mark.parametrize("kwargs, field, detail", [
    (dict(drop="rlnImageName"), "column rlnImageName", "missing"),
    (dict(rot="abc"), "column rlnAnglePsi", r"expected a number, got 'abc' \(row 2\)"),
    (dict(tilt="190.0"), "column rlnAngleTilt", r"\[0, 180\].*got 190\.0 \(row 2\)"),
    (dict(rot="400"), "column rlnAnglePsi", r"\[-360, 360\]"),
    (dict(rot="nan"), "column rlnAnglePsi", "finite"),
    (dict(px2="1.5"), "column rlnImagePixelSize", "one pixel size per data set"),
])
def test_read_errors_name_file_and_field(tmp_path, kwargs, field, detail):
    star = _star31(tmp_path, **kwargs)
    with pytest.raises(InputError, match=rf"bad\.star: {field}: .*{detail}"):
        read_particles(star)


@pytest.mark.parametrize("name, detail", [("0@s.mrcs", "N >= 1"), ("x@s.mrcs", "N >= 1")])
def test_bad_image_name(tmp_path, name, detail):
    star = tmp_path / "bad.star"
    star.write_text(f"data_\nloop_\n_rlnImageName #1\n_rlnPixelSize #2\n_rlnImageSize #3\n"
                    f"1@s.mrcs 1.0 8\n{name} 1.0 8\n")
    with pytest.raises(InputError, match=rf"bad\.star: column rlnImageName: .*{detail}.*row 2"):
        read_particles(star)


def test_unknown_optics_group(tmp_path):
    text = OPTICS_31.format(px2="1.77") + PARTICLES_31.format(tilt="1", rot="1")
    star = tmp_path / "bad.star"
    star.write_text(text.replace("MotionCorr/mic2.mrc            2", "MotionCorr/mic2.mrc 7"))
    with pytest.raises(InputError, match=r"bad\.star: column rlnOpticsGroup: .*got 7 \(row 4"):
        read_particles(star)


def test_load_particle_images_groups_stacks(relion31):
    star, stacks = relion31
    p = read_particles(star)
    order = [3, 2, 0, 1, 0]
    expected = [stacks["mic2"][0], stacks["mic1"][2], stacks["mic1"][0], stacks["mic1"][1],
                stacks["mic1"][0]]
    images = load_particle_images(p, order)
    assert images.dtype == np.float32 and images.shape == (5, 16, 16)
    np.testing.assert_array_equal(images, np.stack(expected))
    path, index = resolve_image_path(p, 2)
    assert os.path.isabs(path) and path.endswith(os.path.join("job007", "mic1.mrcs"))
    assert index == 2


def test_load_errors(relion31):
    star, _ = relion31
    p = read_particles(star)
    past = p.replace(image_names=p.image_names[:3] + ("000005@Extract/job007/mic1.mrcs",))
    with pytest.raises(InputError, match=r"mic1\.mrcs: image index: .*stack length 3.*000005"):
        load_particle_images(past, [3])
    missing = p.replace(image_names=p.image_names[:3] + ("1@Extract/none.mrcs",))
    with pytest.raises(InputError, match=r"none\.mrcs: file: .*not found"):
        load_particle_images(missing, [0, 3])
    with pytest.raises(InputError, match=r"mic1\.mrcs: header voxel size: expected 2\.5 .*1\.77"):
        load_particle_images(p.replace(pixel_size_angstrom=2.5), [0])
    with pytest.raises(InputError, match=r"mic2\.mrcs: box size: expected 32"):
        load_particle_images(p.replace(box_size=32), [3])


def test_subtomograms_3d(tmp_path):
    rng = np.random.default_rng(3)
    vols = rng.standard_normal((3, 8, 8, 8)).astype(np.float32)
    os.makedirs(tmp_path / "Subtomo")
    for i, v in enumerate(vols):
        write_map(tmp_path / f"Subtomo/p{i}.mrc", v, 4.0)
    star = tmp_path / "sub.star"
    star.write_text(
        "# version 30001\n\ndata_optics\n\nloop_\n_rlnOpticsGroupName #1\n_rlnOpticsGroup #2\n"
        "_rlnVoltage #3\n_rlnSphericalAberration #4\n_rlnAmplitudeContrast #5\n"
        "_rlnImagePixelSize #6\n_rlnImageSize #7\n_rlnImageDimensionality #8\n"
        "opticsGroup1 1 300.0 2.7 0.1 4.000000 8 3\n\n"
        "# version 30001\n\ndata_particles\n\nloop_\n_rlnImageName #1\n_rlnOpticsGroup #2\n"
        "_rlnOriginXAngst #3\n_rlnOriginYAngst #4\n_rlnOriginZAngst #5\n"
        + "".join(f"Subtomo/p{i}.mrc 1 0.0 1.0 {i}.5\n" for i in range(3)))
    p = read_particles(star)
    assert p.dimensionality == 3 and p.origins_angstrom.shape == (3, 3)
    np.testing.assert_allclose(p.origins_angstrom[:, 2], [0.5, 1.5, 2.5])
    assert resolve_image_path(p, 1) == (os.path.normpath(str(tmp_path / "Subtomo/p1.mrc")),
                                        None)
    np.testing.assert_array_equal(load_particle_images(p, [2, 0]), vols[[2, 0]])


def _particle_set(n, dim, root, draw):
    def f(lo, hi, shape):
        size = int(np.prod(shape))
        return np.array(draw(st.lists(st.floats(lo, hi), min_size=size, max_size=size))).reshape(shape)
    triples = [(300.0, 2.7, 0.1), (200.0, 2.0, 0.07), (300.0, 0.01, 0.1)]
    pick = draw(st.lists(st.integers(0, 2), min_size=n, max_size=n))
    ctf = CTFParams(
        defocus_u_angstrom=f(0, 5e4, n), defocus_v_angstrom=f(0, 5e4, n),
        defocus_angle_deg=f(-180, 180, n), voltage_kv=np.array([triples[k][0] for k in pick]),
        cs_mm=np.array([triples[k][1] for k in pick]),
        amplitude_contrast=np.array([triples[k][2] for k in pick]),
        phase_shift_deg=f(0, 180, n), bfactor_angstrom2=f(-200, 200, n), scale=f(0.1, 2, n))
    euler = np.stack([f(-360, 360, n), f(0, 180, n), f(-360, 360, n)], axis=1)
    if dim == 2:
        names = tuple(f"{i + 1:06d}@Extract/s{i % 2}.mrcs" for i in range(n))
    else:
        names = tuple(f"Subtomo/p{i}.mrc" for i in range(n))
    subset = np.array(draw(st.lists(st.integers(1, 2), min_size=n, max_size=n)))
    return ParticleSet(
        image_names=names, euler_deg=euler, origins_angstrom=f(-100, 100, (n, dim)), ctf=ctf,
        pixel_size_angstrom=draw(st.floats(0.3, 10)), box_size=2 * draw(st.integers(2, 200)),
        dimensionality=dim, root=str(root),
        random_subset=subset if draw(st.booleans()) else None,
        ctf_image_names=tuple(f"Ctf/c{i}.mrc" for i in range(n)) if draw(st.booleans())
        else None,
        extra={"rlnClassNumber": np.array(draw(st.lists(st.integers(1, 50), min_size=n,
                                                        max_size=n))),
               "rlnMicrographName": np.array([f"mic{i}.mrc" for i in range(n)], dtype=object)})


@FAST
@given(n=st.integers(1, 6), dim=st.sampled_from([2, 3]), data=st.data())
def test_write_read_round_trip(tmp_path_factory, n, dim, data):
    root = tmp_path_factory.mktemp("proj")
    p = _particle_set(n, dim, root, data.draw)
    os.makedirs(root / "job001")
    star = root / "job001" / "out.star"
    write_particles(star, p)
    q = read_particles(star)
    assert len(q) == n and q.dimensionality == dim and q.box_size == p.box_size
    assert q.pixel_size_angstrom == pytest.approx(p.pixel_size_angstrom, rel=1e-11)
    for i in range(n):  # names were rewritten (absolute: outside the working directory)
        assert resolve_image_path(q, i) == resolve_image_path(p, i)
    close = dict(rtol=1e-10, atol=1e-9)
    np.testing.assert_allclose(q.euler_deg, p.euler_deg, **close)
    np.testing.assert_allclose(q.origins_angstrom, p.origins_angstrom, **close)
    for key, value in p.ctf.__dict__.items():
        np.testing.assert_allclose(getattr(q.ctf, key), value, err_msg=key, **close)
    if p.random_subset is None:
        assert q.random_subset is None
    else:
        np.testing.assert_array_equal(q.random_subset, p.random_subset)
    if p.ctf_image_names is None:
        assert q.ctf_image_names is None
    else:
        assert [locate(q.root, a) for a in q.ctf_image_names] == [
            str(root / "Ctf" / f"c{i}.mrc") for i in range(n)]
    assert set(q.extra) == set(p.extra)
    for key in p.extra:
        assert list(q.extra[key]) == list(p.extra[key])


def test_write_relative_names_and_optics_groups(tmp_path, monkeypatch):
    n = 3
    ctf = CTFParams(**{**CTFParams.constant(n).__dict__,
                       "voltage_kv": np.array([300.0, 200.0, 300.0])})
    p = ParticleSet(image_names=("000001@Extract/a.mrcs", "000002@Extract/a.mrcs",
                                 "/abs/b.mrcs"),
                    euler_deg=np.zeros((n, 3)), origins_angstrom=np.zeros((n, 2)), ctf=ctf,
                    pixel_size_angstrom=1.0, box_size=16, root=str(tmp_path / "proj"))
    os.makedirs(tmp_path / "proj" / "Refine3D")
    os.makedirs(tmp_path / "proj" / "Extract")
    (tmp_path / "proj" / "Extract" / "a.mrcs").touch()
    star = tmp_path / "proj" / "Refine3D" / "run.star"
    monkeypatch.chdir(tmp_path / "proj")          # RELION's project folder
    write_particles(star, p)
    q = read_particles(star)
    # relative to the project folder, as RELION's own jobs write them; outside it: absolute
    assert q.image_names == ("000001@Extract/a.mrcs", "000002@Extract/a.mrcs", "/abs/b.mrcs")
    assert resolve_image_path(q, 0) == (str(tmp_path / "proj" / "Extract" / "a.mrcs"), 0)
    monkeypatch.chdir(tmp_path)                   # read from elsewhere: found above the STAR
    assert resolve_image_path(q, 1) == (str(tmp_path / "proj" / "Extract" / "a.mrcs"), 1)
    assert resolve_image_path(q, 2) == ("/abs/b.mrcs", None)
    monkeypatch.chdir(tmp_path / "proj")          # a STAR written outside the project folder
    os.makedirs(tmp_path / "elsewhere")
    write_particles(tmp_path / "elsewhere" / "run.star", p)
    monkeypatch.chdir(tmp_path / "elsewhere")
    r = read_particles(tmp_path / "elsewhere" / "run.star")
    assert r.image_names[0] == f"000001@{tmp_path / 'proj' / 'Extract' / 'a.mrcs'}"
    assert resolve_image_path(r, 0) == (str(tmp_path / "proj" / "Extract" / "a.mrcs"), 0)
    np.testing.assert_array_equal(q.optics_group, [1, 2, 1])
    text = star.read_text()
    assert text.startswith("# version 30001\n")
    assert "opticsGroup1" in text and "opticsGroup2" in text


def test_unknown_columns_survive_rewrite(relion31, tmp_path):
    star, _ = relion31
    p = read_particles(star)
    out = tmp_path / "copy.star"
    write_particles(out, p)
    text = out.read_text()
    for col in ("_rlnCoordinateX", "_rlnMicrographName", "_rlnClassNumber"):
        assert col in text
    q = read_particles(out)
    for key, value in p.extra.items():
        assert list(q.extra[key]) == list(value)
    np.testing.assert_array_equal(q.optics_group, p.optics_group)


@pytest.mark.relion
def test_relion_reads_written_particles(relion31, tmp_path, monkeypatch):
    star, _ = relion31
    monkeypatch.chdir(tmp_path)                   # the project folder: names stay as read
    p = read_particles(star)
    out = tmp_path / "written.star"
    write_particles(out, p)
    printed = subprocess.run(["relion_star_printtable", str(out), "data_particles",
                              "rlnImageName", "rlnAngleRot"], capture_output=True, text=True,
                             check=True, timeout=60).stdout.split("\n")
    rows = [line.split() for line in printed if line.strip()]
    assert [r[0] for r in rows] == list(p.image_names)
    np.testing.assert_allclose([float(r[1]) for r in rows], p.euler_deg[:, 0], atol=1e-6)
    optics = subprocess.run(["relion_star_printtable", str(out), "data_optics",
                             "rlnImagePixelSize", "rlnVoltage"], capture_output=True,
                            text=True, check=True, timeout=60).stdout.split()
    assert [float(x) for x in optics] == [1.77, 300.0, 1.77, 200.0]


def test_names_relative_to_the_working_directory_are_found(tmp_path, monkeypatch):
    """RELION writes run_data.star in a job folder with names relative to the project."""
    from cryoalign.io.mrc import write_stack
    from cryoalign.io.relion import load_particle_images, read_particles
    stack = np.arange(2 * 16 * 16, dtype=np.float32).reshape(2, 16, 16)
    (tmp_path / "Extract").mkdir()
    (tmp_path / "Refine3D").mkdir()
    write_stack(tmp_path / "Extract" / "parts.mrcs", stack, 2.0)
    (tmp_path / "Refine3D" / "run_data.star").write_text(
        "# version 30001\n\ndata_optics\n\nloop_\n_rlnOpticsGroup #1\n_rlnImagePixelSize #2\n"
        "_rlnImageSize #3\n_rlnImageDimensionality #4\n_rlnVoltage #5\n"
        "_rlnSphericalAberration #6\n_rlnAmplitudeContrast #7\n1 2.0 16 2 300 2.7 0.1\n\n"
        "# version 30001\n\ndata_particles\n\nloop_\n_rlnImageName #1\n_rlnOpticsGroup #2\n"
        "000002@Extract/parts.mrcs 1\n000001@Extract/parts.mrcs 1\n")
    monkeypatch.chdir(tmp_path)
    p = read_particles(tmp_path / "Refine3D" / "run_data.star")
    np.testing.assert_array_equal(load_particle_images(p, np.array([0, 1])), stack[::-1])


@pytest.mark.parametrize("column, value, warned", [
    ("rlnBeamTiltX", "0.35", True), ("rlnBeamTiltX", "0.0", False),
    ("rlnOddZernike", "[0.0,0.12]", True), ("rlnOddZernike", "[0.0,-0.0]", False),
    ("rlnMagMat01", "0.01", True), ("rlnMagMat00", "1.0", False)])
def test_ignored_optics_columns_are_named_in_a_warning(tmp_path, caplog, column, value, warned):
    """Beam tilt, odd Zernikes and a magnification matrix would change the model; cryoalign
    does not model them, so reading a file that sets them says so (and still reads it)."""
    text = OPTICS_31.format(px2="1.770000").replace(
        "_rlnImageDimensionality #9\n", f"_rlnImageDimensionality #9\n_{column} #10\n")
    rows = [line for line in text.split("\n") if line.startswith("opticsGroup")]
    for row in rows:
        text = text.replace(row, f"{row} {value}")
    star = tmp_path / "p.star"
    star.write_text(text + PARTICLES_31.format(tilt="170.000000", rot="-350.000000"))
    for k in ("mic1", "mic2"):
        _stack(str(tmp_path / f"Extract/job007/{k}.mrcs"), 3, seed=1)
    with caplog.at_level("WARNING", logger="cryoalign"):
        read_particles(star)
    named = [r.getMessage() for r in caplog.records if column in r.getMessage()]
    assert bool(named) == warned, caplog.text
