"""2D classification on simulated images of three very different objects: a top view and
a side view of the shipped phantom and a dumbbell, each at random in-plane angles, origins
and CTFs (the project's simulator), 64 px."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from scipy.optimize import linear_sum_assignment

from cryoalign.density.phantom import load_phantom
from cryoalign.io.mrc import write_stack
from cryoalign.io.relion import read_particles, write_particles
from cryoalign.optics.noise import add_noise_at_snr, noise_sigma_for_snr
from cryoalign.runs.classify2d_run import classify2d
from cryoalign.runs.datasets import as_picked
from cryoalign.simulate.particles2d import SPAConfig, random_particle_set, source_image_chunks

N, SNR = 240, 0.1
VIEWS = np.array([[0.0, 0.0], [0.0, 90.0], [0.0, 0.0]])      # (rot, tilt) of each object


def dumbbell(d: int) -> np.ndarray:
    """Two Gaussian balls of unequal size along x (no in-plane symmetry but the mirror)."""
    z, y, x = np.mgrid[:d, :d, :d] - d // 2
    return (np.exp(-((x - 10) ** 2 + y ** 2 + z ** 2) / 18.0)
            + 0.6 * np.exp(-((x + 9) ** 2 + (y - 4) ** 2 + z ** 2) / 8.0)).astype(np.float32)


def projections(volumes, truth, particles):
    images = np.empty((len(particles), particles.box_size, particles.box_size), np.float32)
    sources = np.where(truth == 2, 1, 0)
    for sl, block in source_image_chunks(volumes, sources, particles, apply_ctf=True):
        images[sl] = block
    return images


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    folder = tmp_path_factory.mktemp("class2d")
    volume, pixel = load_phantom()
    rng = np.random.default_rng(3)
    particles = random_particle_set(SPAConfig(n_particles=N, max_shift_px=2.0), 64, pixel, rng)
    truth = rng.permutation(np.arange(N) % 3)
    euler = particles.euler_deg.copy()
    euler[:, :2] = VIEWS[truth]
    particles = particles.replace(euler_deg=euler, root=str(folder))
    volumes = [volume, dumbbell(64) * volume.max()]
    clean = projections(volumes, truth, particles)
    images = add_noise_at_snr(clean, noise_sigma_for_snr(clean, SNR), rng)
    write_stack(folder / "particles.mrcs", images, pixel)
    write_particles(folder / "picked.star", as_picked(particles), project=folder)
    return folder, particles, truth, volumes


@pytest.fixture(scope="module")
def result(dataset):
    folder, _, _, _ = dataset
    return classify2d(folder / "picked.star", n_classes=3, diameter_angstrom=170.0, max_iter=8, seed=1)


def matched(found: np.ndarray, truth: np.ndarray) -> tuple[float, dict[int, int]]:
    """Accuracy under the best one-to-one class <-> object matching, and the matching."""
    table = np.zeros((3, 3))
    np.add.at(table, (found, truth), 1)
    rows, cols = linear_sum_assignment(-table)
    return table[rows, cols].sum() / len(found), dict(zip(cols.tolist(), rows.tolist()))


def circular_mean_deg(angles: np.ndarray) -> float:
    return float(np.rad2deg(np.angle(np.mean(np.exp(1j * np.deg2rad(angles))))))


def wrapped(angles: np.ndarray) -> np.ndarray:
    return (np.asarray(angles) + 180.0) % 360.0 - 180.0


def test_classes_recover_the_objects(result, dataset):
    _, _, truth, _ = dataset
    accuracy, _ = matched(result.state.class_number, truth)
    assert accuracy >= 0.95


def test_in_plane_angles_follow_the_true_rotation(result, dataset):
    """Within a class, found psi minus true psi is one constant (the class's own frame)."""
    _, particles, truth, _ = dataset
    _, match = matched(result.state.class_number, truth)
    for obj in (0, 1):                         # the phantom's views (the dumbbell has a mirror)
        members = (result.state.class_number == match[obj]) & (truth == obj)
        diff = result.state.psi_deg[members] - particles.euler_deg[members, 2]
        spread = np.abs(wrapped(diff - circular_mean_deg(diff)))
        assert np.median(spread) < 6.0


def test_class_average_matches_the_true_projection(result, dataset):
    """The class average correlates with the object's noise-free projection in the class's
    frame (psi = the mean true-minus-found angle), at the best shift."""
    _, particles, truth, volumes = dataset
    _, match = matched(result.state.class_number, truth)
    for obj in range(3):
        members = (result.state.class_number == match[obj]) & (truth == obj)
        psi = circular_mean_deg(particles.euler_deg[members, 2] - result.state.psi_deg[members])
        one = particles.take(np.flatnonzero(members)[:1])
        one = one.replace(euler_deg=np.array([[*VIEWS[obj], psi]]), origins_angstrom=np.zeros((1, 2)))
        sources = np.array([1 if obj == 2 else 0])
        projection = next(source_image_chunks(volumes, sources, one, apply_ctf=False))[1][0]
        average = result.classes[match[obj]]
        a, b = average - average.mean(), projection - projection.mean()
        cc = np.fft.ifft2(np.fft.fft2(a) * np.conj(np.fft.fft2(b))).real
        assert cc.max() / np.sqrt((a ** 2).sum() * (b ** 2).sum()) > 0.8


def cli(*args: str, cwd: Path) -> subprocess.CompletedProcess:
    env = dict(os.environ, PYTHONPATH=str(Path(__file__).resolve().parents[1]))
    return subprocess.run([sys.executable, "-m", "cryoalign.cli.main", "-q", "classify2d", *args],
                          cwd=cwd, capture_output=True, text=True, timeout=600, env=env)


def test_continue_resumes_to_the_same_classes(dataset, tmp_path):
    folder, _, _, _ = dataset
    common = ["--particles", str(folder / "picked.star"), "--k", "3", "--diameter", "170"]
    whole = cli(*common, "--out", "whole", "--max-iter", "2", cwd=tmp_path)
    assert whole.returncode == 0, whole.stderr
    first = cli(*common, "--out", "parts", "--max-iter", "1", cwd=tmp_path)
    assert first.returncode == 0, first.stderr
    again = cli(*common, "--out", "parts", "--max-iter", "2", "--continue", cwd=tmp_path)
    assert again.returncode == 0, again.stderr
    metrics = json.loads((tmp_path / "parts" / "metrics.json").read_text())
    assert [h["iteration"] for h in metrics["iterations"]] == [1, 2]
    assert metrics["seed"] == 0
    a, b = (read_particles(tmp_path / run / "particles.star") for run in ("whole", "parts"))
    np.testing.assert_array_equal(a.extra["rlnClassNumber"], b.extra["rlnClassNumber"])
    np.testing.assert_allclose(a.euler_deg[:, 2], b.euler_deg[:, 2])
    for name in ("classes.mrcs", "gallery.png"):
        assert (tmp_path / "parts" / name).stat().st_size > 0
    assert set(a.extra) >= {"rlnClassNumber", "rlnMaxValueProbDistribution", "rlnCryoalignClassPosterior"}


@pytest.mark.parametrize("args, message", [
    (["--k", "0"], "n_classes = 0: expected an integer from 1 to 200"),
    (["--k", "201"], "n_classes = 201"),
    (["--k", "3", "--offset-step", "0"], "offset_step_px = 0.0"),
    (["--k", "3", "--diameter", "900"], "larger than the box"),
    (["--k", "3", "--psi-step", "0"], "psi_step_deg = 0.0"),
])
def test_bad_input_is_refused(dataset, tmp_path, args, message):
    folder, _, _, _ = dataset
    run = cli("--particles", str(folder / "picked.star"), "--out", "bad", *args, cwd=tmp_path)
    assert run.returncode == 2
    assert message in run.stderr
