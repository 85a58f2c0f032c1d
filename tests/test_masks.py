"""Dynamic solvent masks: core, dilation and soft edge against the distance to a ball."""

from __future__ import annotations

import subprocess

import numpy as np
import pytest
from scipy import ndimage

from cryoalign.fourier.filters import lowpass
from cryoalign.io.mrc import read_map, write_map
from cryoalign.reconstruct.masks import dynamic_mask, threshold_mask


def _ball(box: int, centre, radius: float, value: float = 1.0) -> np.ndarray:
    z, y, x = np.indices((box,) * 3)
    return value * (np.sqrt((x - centre[0]) ** 2 + (y - centre[1]) ** 2 + (z - centre[2]) ** 2) <= radius)


def test_the_mask_is_one_over_the_density_and_falls_off_as_a_cosine_of_the_distance():
    box, pixel = 48, 2.0
    volume = _ball(box, (24, 24, 24), 8.0)
    mask = dynamic_mask(volume, pixel, lowpass_angstrom=2 * pixel, threshold=0.5,
                        dilate_angstrom=4.0, edge_angstrom=8.0)
    z, y, x = np.indices((box,) * 3)
    r = np.sqrt((x - 24) ** 2 + (y - 24) ** 2 + (z - 24) ** 2)
    assert np.all(mask[volume > 0] == 1.0)
    # beyond the ball's surface (8 px = 16 Å): 1 up to +4 Å, a raised cosine over 8 Å, then 0
    outside = (r - 8.0) * pixel
    expected = 0.5 * (1 + np.cos(np.pi * np.clip((outside - 4.0) / 8.0, 0, 1)))
    shell = (outside > 2.0) & (outside < 14.0)
    assert np.abs(mask[shell] - expected[shell]).max() < 0.25      # one voxel of distance
    assert np.all(mask[outside > 14.0] == 0.0)


def test_small_noise_blobs_are_left_out():
    box, pixel = 48, 2.0
    volume = _ball(box, (20, 24, 24), 7.0) + _ball(box, (40, 40, 8), 1.5, 0.9)
    mask = dynamic_mask(volume, pixel, lowpass_angstrom=2 * pixel, threshold=0.5, dilate_angstrom=2.0,
                        edge_angstrom=2.0)
    assert mask[24, 24, 20] == 1.0 and mask[8, 40, 40] == 0.0


def test_the_separate_subunits_of_an_assembly_are_all_kept():
    """Four equal balls that do not touch (a D2 assembly of separate subunits): each is
    inside the mask, not only the largest region."""
    box, pixel = 48, 2.0
    centres = [(34, 28, 27), (14, 20, 27), (34, 20, 21), (14, 28, 21)]
    volume = sum(_ball(box, c, 4.0) for c in centres)
    mask = dynamic_mask(volume, pixel, lowpass_angstrom=2 * pixel, threshold=0.5, dilate_angstrom=2.0,
                        edge_angstrom=2.0)
    assert all(mask[z, y, x] == 1.0 for x, y, z in centres)
    assert mask[24, 24, 24] < 1.0                     # and the gap between them is not


def test_the_dynamic_mask_stays_soft_at_coarse_sampling():
    """6 Å of extension and edge at 6 Å/px: still an extension and a soft edge (where the
    strict whole-voxel steps of relion_mask_create would give a hard mask)."""
    box, pixel = 32, 6.0
    volume = _ball(box, (16, 16, 16), 5.0)
    mask = dynamic_mask(volume, pixel, lowpass_angstrom=2 * pixel, threshold=0.5)
    smooth = lowpass(volume, 2 * pixel, pixel)
    core = smooth > 0.5 * smooth.max()
    assert (mask == 1.0).sum() > 1.5 * core.sum()                  # extended by a voxel all round
    assert np.sum((mask > 0.05) & (mask < 0.95)) > 100                # and a soft edge


def test_a_flat_map_is_not_masked():
    for volume in (np.zeros((16, 16, 16)), np.ones((16, 16, 16))):
        assert np.all(dynamic_mask(volume, 2.0) == 1.0)


@pytest.mark.relion
def test_threshold_mask_equals_relion_mask_create(tmp_path):
    """``threshold_mask`` against ``relion_mask_create`` on the same map: low-pass,
    threshold, extension (grown and shrunk, whole and fractional pixels) and soft edge."""
    box, pixel = 48, 2.0
    rng = np.random.default_rng(3)
    volume = (_ball(box, (24, 24, 20), 8.0) + _ball(box, (30, 14, 30), 5.0, 0.3)
              + 0.05 * rng.standard_normal((box,) * 3)).astype(np.float32)
    write_map(tmp_path / "map.mrc", volume, pixel)
    for extend_px, edge_px, lowpass_angstrom in ((2, 4, None), (3, 3, 8.0), (2.5, 3.5, None), (-1, 2, 10.0)):
        args = ["--i", str(tmp_path / "map.mrc"), "--o", str(tmp_path / "relion.mrc"), "--ini_threshold",
                "0.5", "--extend_inimask", str(extend_px), "--width_soft_edge", str(edge_px)]
        if lowpass_angstrom:
            args += ["--lowpass", str(lowpass_angstrom)]
        subprocess.run(["relion_mask_create", *args],
                       check=True, capture_output=True)
        theirs = read_map(tmp_path / "relion.mrc")[0]
        ours = threshold_mask(volume, pixel, 0.5, lowpass_angstrom, extend_px * pixel, edge_px * pixel)
        differ = np.abs(ours - theirs) > 1e-3
        allowed = 0.002 if lowpass_angstrom else 1e-6            # the low-pass's rounding of its edge
        assert theirs.max() == 1.0 and differ.mean() < allowed, (extend_px, differ.sum())


def test_a_finely_sampled_map_gets_the_mask_of_the_direct_computation():
    """At 0.75 Å/px the envelope is found on a 4x binned grid: it matches the low-pass,
    threshold and distance transform done at the map's own sampling (written out here)."""
    box, pixel = 96, 0.75
    volume = (_ball(box, (48, 48, 48), 16.0) + 0.6 * _ball(box, (48, 48, 72), 8.0)).astype(np.float32)
    mask = dynamic_mask(volume, pixel)
    smooth = lowpass(volume, 15.0, pixel)
    core = smooth > 0.2 * smooth.max()
    distance = ndimage.distance_transform_edt(~core) * pixel
    expected = 0.5 * (1 + np.cos(np.pi * np.clip((distance - 6.0) / 6.0, 0, 1)))
    assert np.mean(np.abs(mask - expected) > 0.25) < 0.01

    def radius_px(m):                       # of the ball with the mask's volume
        return (3 * m.sum() / (4 * np.pi)) ** (1 / 3)

    assert abs(radius_px(mask) - radius_px(expected)) < 0.5    # within half a voxel of the map
