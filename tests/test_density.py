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


@pytest.mark.parametrize("method", ["gaussian", "electron"])
def test_an_assembled_model_is_the_sum_of_the_moved_monomer_s_copies(method):
    """``--assemble C4 --radius 24``: the map is exactly C4 about z (90° on the grid), equals
    the sum of the monomer maps moved to each copy's place, and its centroid is on the axis."""
    from cryoalign.geometry.symmetry import point_group
    ops = point_group("C4").operators
    kwargs = dict(method=method, sigma_angstrom=1.5)
    assembled = density_from_model(MODEL, 96, 3.0, assembly=ops, assembly_radius_angstrom=24.0, **kwargs)
    z, y, x = np.indices(assembled.shape)
    quarter = assembled[z, (48 + (x - 48)) % 96, (48 - (y - 48)) % 96]     # V(S r), S = 90° about z
    assert np.corrcoef(quarter.ravel(), assembled.ravel())[0, 1] > 0.9999
    monomer = density_from_model(MODEL, 96, 3.0, assembly=ops[:1], assembly_radius_angstrom=24.0, **kwargs)
    on_axis = density_from_model(MODEL, 96, 3.0, **kwargs)
    assert np.abs(np.roll(on_axis, 8, axis=2) - monomer).max() < 1e-3 * on_axis.max()   # 24 Å = 8 px
    mass = assembled.clip(0)
    centroid = [(a * mass).sum() / mass.sum() for a in (x, y, z)]
    np.testing.assert_allclose(centroid, 48, atol=0.2)
    np.testing.assert_allclose(assembled.sum(), 4 * monomer.sum(), rtol=1e-3)
    with pytest.raises(ValueError, match="assembly of 4 copies .* does not fit"):
        density_from_model(MODEL, 64, 3.0, assembly=ops, assembly_radius_angstrom=70.0, **kwargs)
