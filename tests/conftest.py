"""Shared fixtures: small phantoms and a seeded generator; RELION binaries detection."""

from __future__ import annotations

import shutil

import numpy as np
import pytest
from scipy.ndimage import gaussian_filter


def pytest_collection_modifyitems(config, items):
    """Skip ``relion``-marked tests when RELION's binaries are not on PATH."""
    if shutil.which("relion_project") and shutil.which("relion_reconstruct"):
        return
    skip = pytest.mark.skip(reason="RELION binaries (relion_project, relion_reconstruct) not on PATH")
    for item in items:
        if "relion" in item.keywords:
            item.add_marker(skip)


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


@pytest.fixture(scope="session")
def phantom_48() -> np.ndarray:
    return blob_phantom(48)


@pytest.fixture(scope="session")
def cftr_map():
    from cryoalign.density.phantom import load_phantom
    return load_phantom()
