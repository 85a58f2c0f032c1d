"""Phase-flipped and CTF-premultiplied images (``rlnCtfDataArePhaseFlipped``,
``rlnCtfDataAreCtfPremultiplied``, ``--phase-flipped``): weighted as RELION weights them,
in the reconstruction (against ``relion_reconstruct --ctf_phase_flipped``) and in the
refinement (flipped images give the poses of the same images unflipped)."""

from __future__ import annotations

import mrcfile
import numpy as np
import pytest
from relion_tools import run_relion

from cryoalign.cli.main import main as cli
from cryoalign.errors import InputError
from cryoalign.fourier.transforms import irfft_centered, rfft_centered
from cryoalign.geometry.rotations import euler_to_matrix, geodesic_distance_deg
from cryoalign.io.mrc import write_map, write_stack
from cryoalign.io.relion import load_particle_images, read_particles, write_particles
from cryoalign.io.star import read_star
from cryoalign.optics.ctf import ctf_2d
from cryoalign.simulate.particles2d import SPAConfig, random_particle_set
from cryoalign.validate.fsc import fsc


def min_to(curve, fraction: float) -> float:
    """The least FSC over shells 1 .. ``fraction`` of Nyquist."""
    d = 2 * (len(curve.values) - 1)
    return float(curve.values[1: int(round(fraction * d / 2)) + 1].min())


def flipped(images: np.ndarray, particles) -> np.ndarray:
    """The images multiplied by sign(CTF) in Fourier space (an independent flip: numpy's
    rfft of the centred image, RELION's CTF sign)."""
    d = particles.box_size
    c = ctf_2d(particles.ctf, d, particles.pixel_size_angstrom)
    spectra = np.fft.rfft2(np.fft.ifftshift(images, axes=(-2, -1)))
    out = np.fft.fftshift(np.fft.irfft2(spectra * np.sign(c), s=(d, d)), axes=(-2, -1))
    return out.astype(np.float32)


def test_numpy_flip_matches_the_package_transform(small_spa_dataset):
    """The test's flip is the package's centred rfft convention (so the two agree on what
    'multiplied by sign(CTF)' means)."""
    folder = small_spa_dataset(n=20, snr=0.5, seed=8, max_shift_px=1.5)
    p = read_particles(folder / "sim" / "particles.star")
    x = load_particle_images(p, np.arange(len(p)))
    c = ctf_2d(p.ctf, p.box_size, p.pixel_size_angstrom)
    ours = irfft_centered(rfft_centered(x, 2) * np.sign(c), (p.box_size,) * 2)
    np.testing.assert_allclose(flipped(x, p), ours, atol=1e-4 * np.abs(x).max())
    assert np.abs(flipped(x, p) - x).max() > 0.1 * np.abs(x).max()   # the flip changes them


@pytest.mark.relion
def test_phase_flipped_stack_reconstructs_like_relion(tmp_path, cftr_map):
    """``relion_project --ctf --ctf_phase_flip`` (images times |CTF|): our reconstruction
    with --phase-flipped matches ``relion_reconstruct --ctf --ctf_phase_flipped`` on the
    same stack to 0.9 Nyquist; without the flag it does not (the full CTF undoes the flip's
    signs past the first zero)."""
    volume, pixel = cftr_map
    write_map(tmp_path / "map.mrc", volume, pixel)
    poses = random_particle_set(SPAConfig(n_particles=1500, max_shift_px=3.0), volume.shape[0], pixel,
                                np.random.default_rng(5), stack_name="unused.mrcs")
    write_particles(tmp_path / "poses.star", poses.replace(root=str(tmp_path)))
    run_relion(["relion_project", "--i", "map.mrc", "--o", "flip", "--ang", "poses.star", "--ctf",
                "--ctf_phase_flip"], tmp_path)
    run_relion(["relion_reconstruct", "--i", "flip.star", "--o", "relion.mrc", "--ctf",
                "--ctf_phase_flipped"], tmp_path)
    star = str(tmp_path / "flip.star")
    assert cli(["reconstruct", "--particles", star, "--out", str(tmp_path / "ours.mrc"),
                "--phase-flipped", "--threads", "2"]) == 0
    assert cli(["reconstruct", "--particles", star, "--out", str(tmp_path / "unflagged.mrc"),
                "--threads", "2"]) == 0
    theirs = mrcfile.read(tmp_path / "relion.mrc")
    ours, unflagged = mrcfile.read(tmp_path / "ours.mrc"), mrcfile.read(tmp_path / "unflagged.mrc")
    assert min_to(fsc(theirs, volume, pixel), 0.9) >= 0.9        # RELION's own flip is right
    assert min_to(fsc(ours, theirs, pixel), 0.9) >= 0.9
    assert min_to(fsc(ours, volume, pixel), 0.9) >= 0.9
    assert min_to(fsc(unflagged, theirs, pixel), 0.9) < 0.5


def test_flag_read_from_optics_and_written_back(small_spa_dataset, tmp_path):
    """rlnCtfDataArePhaseFlipped 1 in data_optics sets the flag on its group's particles
    (what `reconstruct` and `refine` weight by), and write_particles writes it back."""
    folder = small_spa_dataset(n=20, snr=0.5, seed=8, max_shift_px=1.5)
    p = read_particles(folder / "sim" / "particles.star")
    assert p.ctf_phase_flipped is None and p.ctf_premultiplied is None
    write_particles(tmp_path / "flag.star", p.with_ctf_flags(phase_flipped=True))
    blocks = read_star(tmp_path / "flag.star")
    assert list(blocks["optics"]["rlnCtfDataArePhaseFlipped"]) == [1]
    assert "rlnCtfDataAreCtfPremultiplied" not in blocks["optics"]
    q = read_particles(tmp_path / "flag.star")
    assert q.ctf_phase_flipped.tolist() == [True] * len(p) and q.ctf_premultiplied is None
    # the STAR's 0 against the user's --phase-flipped: refused, naming file and column
    blocks["optics"]["rlnCtfDataArePhaseFlipped"] = 0
    from cryoalign.io.star import write_star
    write_star(tmp_path / "zero.star", blocks)
    zero = read_particles(tmp_path / "zero.star")
    assert zero.ctf_phase_flipped.tolist() == [False] * len(p)
    with pytest.raises(InputError, match="zero.star.*rlnCtfDataArePhaseFlipped"):
        zero.with_ctf_flags(phase_flipped=True, source=str(tmp_path / "zero.star"))
    assert cli(["reconstruct", "--particles", str(tmp_path / "zero.star"), "--out",
                str(tmp_path / "r.mrc"), "--phase-flipped"]) == 2


def test_weights_of_flipped_and_premultiplied_images():
    """The E-step's data weight is the CTF the images carry (c, |c|, c^2, as RELION's
    Fctf), the insertion's data factor c, |c| or 1, its weight c^2 for all."""
    from cryoalign.optics.ctf import insertion_ctf, measured_ctf
    c = np.array([[0.5, -0.25, 0.0], [-1.0, 0.75, 0.1], [0.2, -0.6, 1.0]], np.float32)
    flip, pre = np.array([False, True, False]), np.array([False, False, True])
    np.testing.assert_array_equal(measured_ctf(c, flip, pre), [c[0], np.abs(c[1]), c[2] ** 2])
    data, weight = insertion_ctf(c, flip, pre)
    np.testing.assert_array_equal(data, [c[0], np.abs(c[1]), np.ones(3)])
    np.testing.assert_array_equal(weight, c ** 2)
    np.testing.assert_array_equal(measured_ctf(c), c)


def _pose_difference_deg(a, b) -> np.ndarray:
    return geodesic_distance_deg(euler_to_matrix(a.euler_deg), euler_to_matrix(b.euler_deg))


def test_refine_on_flipped_images_gives_the_unflipped_poses(small_spa_dataset, tmp_path):
    """The same noisy images, flipped by sign(CTF) and flagged, refine (from the truth,
    local, same seed) to the poses of the unflipped ones, within 0.05°; unflagged, they
    do not. The flagged run's particles.star keeps the flag."""
    from cryoalign.runs.refine_run import refine
    folder = small_spa_dataset(n=300, snr=0.5, seed=8, max_shift_px=1.5)
    p = read_particles(folder / "sim" / "particles.star")
    images = load_particle_images(p, np.arange(len(p)))
    flip = flipped(images, p)
    write_stack(tmp_path / "flipped.mrcs", flip, p.pixel_size_angstrom)
    star = tmp_path / "flipped.star"
    names = tuple(f"{i + 1:06d}@flipped.mrcs" for i in range(len(p)))
    write_particles(star, p.replace(image_names=names, root=str(tmp_path)), project=tmp_path)
    # the frame hold turns a half only when the turn is significant: near-identical runs can
    # fall on either side of that line, which would hide what this test looks at, the CTF
    options = dict(diameter_angstrom=170.0, global_iterations=0, max_iter=2, threads=2, seed=3,
                   keep_reference_frame=False)
    plain = refine(p, folder / "start.mrc", images=images, **options)
    flagged = refine(star, folder / "start.mrc", tmp_path / "run", phase_flipped=True, **options)
    unflagged = refine(p, folder / "start.mrc", images=flip, **options)
    difference = _pose_difference_deg(flagged.particles, plain.particles)
    assert np.median(difference) <= 0.05, np.median(difference)
    assert np.median(_pose_difference_deg(unflagged.particles, plain.particles)) > 0.05
    written = read_particles(tmp_path / "run" / "particles.star")
    assert written.ctf_phase_flipped.all()
