"""Maps from atomic models: two independent atom models agree; placement and errors."""

from __future__ import annotations

from pathlib import Path

import gemmi
import numpy as np
import pytest
from scipy.ndimage import gaussian_filter

from cryoalign.density.atomic import density_from_model
from cryoalign.density.phantom import load_phantom

MODEL = Path(__file__).resolve().parents[1] / "synthetic" / "6msm.pdb"


def test_electron_and_gaussian_models_agree_after_blur():
    e = density_from_model(MODEL, 64, 3.0, method="electron")
    g = density_from_model(MODEL, 64, 3.0, method="gaussian", sigma_angstrom=1.5)
    assert np.corrcoef(gaussian_filter(e, 1.5).ravel(), gaussian_filter(g, 1.5).ravel())[0, 1] > 0.99


def test_centroid_at_box_centre_and_axes_in_zyx_order():
    st = gemmi.read_structure(str(MODEL))
    xyz = np.array([a.pos.tolist() for ch in st[0] for r in ch for a in r])
    extent = xyz.max(0) - xyz.min(0)                    # (x, y, z) extent in Å
    v = density_from_model(MODEL, 64, 3.0).clip(0)
    zz, yy, xx = np.indices(v.shape)
    centroid = [(a * v).sum() / v.sum() for a in (xx, yy, zz)]
    np.testing.assert_allclose(centroid, 32, atol=0.5)
    # the map's spread along each array axis follows the model's extent along x, y, z
    spread = [np.sqrt(((a - c) ** 2 * v).sum() / v.sum()) for a, c in zip((xx, yy, zz), centroid)]
    assert np.argsort(spread).tolist() == np.argsort(extent).tolist()


def test_model_too_big_for_box_is_refused():
    with pytest.raises(ValueError, match="does not fit"):
        density_from_model(MODEL, 32, 3.0)


def test_missing_model_file():
    from cryoalign.errors import InputError
    with pytest.raises(InputError, match="nope.pdb: atomic model not found"):
        density_from_model("nope.pdb", 64, 3.0)


def test_shipped_phantom_is_the_model_map():
    v, pixel = load_phantom()
    assert v.shape == (64, 64, 64) and pixel == 3.0
    np.testing.assert_allclose(v, density_from_model(MODEL, 64, 3.0), atol=1e-6)
