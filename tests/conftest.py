"""Shared fixtures: small phantoms and a seeded generator; RELION binaries detection."""

from __future__ import annotations

import os
import shutil
import subprocess
from typing import Callable

import numpy as np
import pytest
from scipy.ndimage import gaussian_filter

#: Every RELION binary the ``relion``-marked tests call; without them (and without a reason
#: to expect them, below) those tests are skipped.
RELION_BINARIES = ("relion_project", "relion_reconstruct", "relion_refine", "relion_image_handler",
                   "relion_star_printtable", "relion_mask_create", "relion_postprocess")
#: Set (to anything but "" or "0") by ``.ci/run`` after it installed RELION.
REQUIRE_RELION_ENV = "CRYOALIGN_REQUIRE_RELION"


def dpkg_says_installed(dpkg_status: str) -> bool:
    """Whether ``dpkg -s PACKAGE``'s output says the package is installed."""
    for line in dpkg_status.splitlines():
        if line.startswith("Status:"):
            return line.split()[1:] == ["install", "ok", "installed"]
    return False


def debian_relion_installed() -> bool:
    """Whether Debian's ``relion`` package is installed (``False`` without dpkg)."""
    try:
        out = subprocess.run(["dpkg", "-s", "relion"], capture_output=True, text=True,
                             timeout=30)
    except (OSError, subprocess.TimeoutExpired):
        return False
    return out.returncode == 0 and dpkg_says_installed(out.stdout)


def relion_decision(which: Callable[[str], str | None], required: bool,
                    package_installed: bool) -> tuple[str, str]:
    """``("run", "")``, ``("skip", reason)`` or ``("fail", reason)`` for the ``relion`` tests.

    ``which`` finds a binary on PATH (``shutil.which``). Where RELION is expected
    (``required``: :data:`REQUIRE_RELION_ENV` set, as in CI; or ``package_installed``:
    Debian's package says it is installed) a missing binary is a failure naming it, not a
    skip; elsewhere the tests are skipped when :data:`RELION_BINARIES` are not found."""
    if required or package_installed:
        missing = [b for b in RELION_BINARIES if which(b) is None]
        if not missing:
            return "run", ""
        why = (f"{REQUIRE_RELION_ENV} is set" if required else
               "the Debian package relion is installed (dpkg -s relion)")
        return "fail", (f"RELION is expected ({why}) but {', '.join(missing)} "
                        f"{'is' if len(missing) == 1 else 'are'} not on PATH "
                        f"({os.environ.get('PATH', '')})")
    missing = [b for b in RELION_BINARIES if which(b) is None]
    if missing:
        return "skip", f"RELION binaries ({', '.join(missing)}) not on PATH"
    return "run", ""


_RELION_FAILURE = pytest.StashKey[str]()


def pytest_collection_modifyitems(config, items):
    """Skip ``relion``-marked tests when RELION's binaries are not on PATH, or make them
    fail where RELION is expected (:func:`relion_decision`)."""
    relion_items = [item for item in items if item.get_closest_marker("relion")]
    if not relion_items:
        return
    required = os.environ.get(REQUIRE_RELION_ENV, "") not in ("", "0")
    decision, reason = relion_decision(shutil.which, required,
                                       package_installed=debian_relion_installed())
    if decision == "skip":
        for item in relion_items:
            item.add_marker(pytest.mark.skip(reason=reason))
    elif decision == "fail":
        config.stash[_RELION_FAILURE] = reason


def pytest_runtest_setup(item):
    reason = item.config.stash.get(_RELION_FAILURE, None)
    if reason is not None and item.get_closest_marker("relion"):
        pytest.fail(reason, pytrace=False)


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(20261213)


def blob_phantom(box_size: int, n_blobs: int = 12, seed: int = 0, sigma_px: float = 1.5) -> np.ndarray:
    """An asymmetric map of Gaussian blobs inside a sphere of radius D/4 (independent of the
    package's density code)."""
    r = np.random.default_rng(seed)
    v = np.zeros((box_size,) * 3)
    c = box_size // 2
    for _ in range(n_blobs):
        while True:
            p = r.uniform(-box_size / 4, box_size / 4, 3)
            if np.linalg.norm(p) < box_size / 4:
                break
        v[tuple(np.round(p).astype(int) + c)] += r.uniform(0.5, 1.0)
    return gaussian_filter(v, sigma_px)


#: Integer-exact operators of two groups (RELION's axes), written out independently of
#: cryoalign.geometry.symmetry: C4 about z, D2 with its two-folds along x, y and z.
EXACT_GROUPS = {
    "C4": [np.linalg.matrix_power(np.array([[0, -1, 0], [1, 0, 0], [0, 0, 1]]), k) for k in range(4)],
    "D2": [np.diag(d) for d in ((1, 1, 1), (-1, -1, 1), (1, -1, -1), (-1, 1, -1))],
}


def symmetric_blob_phantom(box_size: int, group: str, n_blobs: int = 12, seed: int = 0,
                           sigma_px: float = 1.5) -> np.ndarray:
    """A map symmetric under ``group`` ("C4" or "D2", :data:`EXACT_GROUPS`): an asymmetric
    monomer of Gaussian blobs within ``0.11 D`` of an off-axis point ``(0.17, 0.07, 0.05) D``
    (x, y, z), copied exactly by each operator (integer points stay on the grid)."""
    r = np.random.default_rng(seed)
    v = np.zeros((box_size,) * 3)
    c = box_size // 2
    centre = np.array([0.17, 0.07, 0.05]) * box_size
    for _ in range(n_blobs):
        while True:
            p = r.uniform(-0.11, 0.11, 3) * box_size
            if np.linalg.norm(p) < 0.11 * box_size:
                break
        xyz, weight = np.round(centre + p).astype(int), r.uniform(0.5, 1.0)
        for op in EXACT_GROUPS[group]:
            x, y, z = op @ xyz + c
            v[z, y, x] += weight
    return gaussian_filter(v, sigma_px)


@pytest.fixture(scope="session")
def phantom_48() -> np.ndarray:
    return blob_phantom(48)


@pytest.fixture(scope="session")
def cftr_map():
    from cryoalign.density.phantom import load_phantom
    return load_phantom()


@pytest.fixture(scope="session")
def small_spa_dataset(tmp_path_factory, cftr_map):
    """A factory of small simulated single-particle datasets of the CFTR phantom, each made
    once a session (cached by its arguments):

    ``small_spa_dataset(n=..., snr=..., seed=..., max_shift_px=..., box=32,
    start_lowpass_angstrom=40.0, private="")`` -> a folder holding ``truth.mrc`` (the phantom
    Fourier-cropped to ``box``: 6 Å/px at 32 px), ``start.mrc`` (the truth low-passed to
    ``start_lowpass_angstrom``, or the truth itself for ``None``) and ``sim/``
    (``particles.mrcs``, ``particles.star``, ``simulation.json``: what
    ``cryoalign simulate spa --map truth.mrc --n N --snr SNR --max-shift-px S --seed SEED``
    writes, with the CTF and the command's other defaults).

    The folders are shared by every module asking for the same arguments: tests must not
    write into them. A module that does (runs written inside it, extra STAR files, files
    moved) asks for a copy of its own with ``private="its name"``."""
    from cryoalign.fourier.filters import fourier_crop, lowpass
    from cryoalign.io.mrc import write_map
    from cryoalign.runs.datasets import write_spa_dataset
    from cryoalign.simulate.particles2d import SPAConfig
    made: dict[tuple, object] = {}

    def make(*, n: int, snr: float | None, seed: int, max_shift_px: float, box: int = 32,
             start_lowpass_angstrom: float | None = 40.0, private: str = ""):
        key = (n, snr, seed, max_shift_px, box, start_lowpass_angstrom, private)
        if key not in made:
            volume, pixel = cftr_map
            small, pixel = fourier_crop(volume, box), pixel * volume.shape[0] / box
            folder = tmp_path_factory.mktemp(f"spa_n{n}_seed{seed}_{private}")
            write_map(folder / "truth.mrc", small, pixel)
            start = small if start_lowpass_angstrom is None else lowpass(small, start_lowpass_angstrom, pixel)
            write_map(folder / "start.mrc", start, pixel)
            config = SPAConfig(n_particles=n, snr=None if snr is None else float(snr),
                               max_shift_px=float(max_shift_px), seed=seed)
            write_spa_dataset(folder / "sim", small, pixel, config,
                              map_source=f"map {folder / 'truth.mrc'}")
            made[key] = folder
        return made[key]
    return make


@pytest.fixture(scope="session")
def cftr_refine_dataset(small_spa_dataset):
    """The refinement tests' recipe (test_refine, test_dask_backend, test_resume):
    ``cftr_refine_dataset(n, private="")`` -> :func:`small_spa_dataset` of ``n`` particles at
    32 px (6 Å/px), SNR 0.5, CTF, shifts ±1.5 px, seed 8, and a 40-Å start."""
    def make(n: int, private: str = ""):
        return small_spa_dataset(n=n, snr=0.5, seed=8, max_shift_px=1.5, private=private)
    return make


def assert_unfiltered_halves(out, diameter_angstrom: float) -> None:
    """``half1_unfil.mrc``/``half2_unfil.mrc`` are valid MRC volumes, carry density beyond the
    particle's sphere (unmasked) and more power in every high shell than the filtered halves,
    and their FSC inside the sphere is the run's reported half-map FSC."""
    import mrcfile

    from cryoalign.fourier.filters import soft_sphere_mask
    from cryoalign.fourier.spectra import power_spectrum
    from cryoalign.io.fsc_table import read_fsc_csv
    from cryoalign.io.mrc import read_map
    from cryoalign.validate.fsc import fsc
    unfil = [read_map(out / f"half{h}_unfil.mrc") for h in (1, 2)]
    filtered = read_map(out / "half1.mrc")[0]
    pixel = unfil[0][1]
    d = filtered.shape[0]
    r = np.sqrt(sum(g ** 2 for g in np.meshgrid(*[np.arange(d) - d // 2] * 3, indexing="ij")))
    ring = (filtered == 0) & (r < d / 2 + 2.5)    # inside the box's soft sphere, beyond the particle's
    for h in (1, 2):
        assert mrcfile.validate(str(out / f"half{h}_unfil.mrc"), print_file=open("/dev/null", "w"))
    assert ring.sum() > 1000 and np.std(unfil[0][0][ring]) > 0.05 * np.std(unfil[0][0])
    high = slice(d // 4, d // 2)
    assert np.all(power_spectrum(unfil[0][0])[high] > power_spectrum(filtered)[high])
    sphere = soft_sphere_mask(d, 0.5 * diameter_angstrom / pixel)
    np.testing.assert_allclose(fsc(unfil[0][0], unfil[1][0], pixel, sphere).values,
                               read_fsc_csv(out / "fsc.csv")["half maps"].values, atol=2e-4)
