"""Rigid alignment of one map onto another, and the hand test (map vs its mirror image).

Projections cannot tell a map from its mirror image, so an ab initio map may have the
wrong hand. :func:`hand_test` aligns ``map`` and its mirror ``mirror_z(map)`` onto a
reference and reports both normalised correlations.

Conventions (docs/conventions.md): volumes ``[z, y, x]``, centre index ``D//2``, vectors
``(x, y, z)``. :func:`align_maps` returns a rotation ``A`` (a pose) and a shift ``s``
(pixels, ``(x, y, z)``) such that the aligned map

    ``aligned(r) = map(A.T @ (r - s))``          (``rotate_map(map, A, s)``)

matches the reference: ``map`` rotated by ``A`` about the centre, then moved by ``s``.

Algorithm: both maps are low-passed (default 20 Å, never finer than 2 px), Fourier-cropped
to a box where the cut-off is about 2 px (at most 32), and masked by a soft sphere. An
exhaustive search over RELION's HEALPix grid (order 1: 4608 rotations, 15°) rotates the
map (trilinear) and takes, for each rotation, the best translation from an FFT
cross-correlation. The best few distinct candidates are refined on finer local grids
(:func:`~cryoalign.geometry.so3_grids.local_grid`, 5°, 1.7°, 0.6°) in a box of up to 48
with a sub-pixel (parabolic) shift, and the final normalised correlation is measured at the
full box on the low-passed maps inside the sphere.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import fft as sfft
from scipy.ndimage import map_coordinates

from cryoalign.fourier.filters import fourier_crop, lowpass, soft_sphere_mask
from cryoalign.geometry.rotations import euler_to_matrix, geodesic_distance_deg, matrix_to_euler
from cryoalign.geometry.so3_grids import healpix_grid, local_grid

__all__ = ["MIRROR", "mirror_z", "rotate_map", "masked_ncc", "AlignmentResult", "align_maps",
           "register_rotation", "HandResult", "hand_test"]

MIRROR = np.diag([1.0, 1.0, -1.0])
"""The mirror ``M = diag(1, 1, -1)`` in ``(x, y, z)``: ``mirror_z(V)(r) = V(M r)``."""


def mirror_z(volume: np.ndarray) -> np.ndarray:
    """The mirror image ``V(M r)``, ``M = diag(1, 1, -1)``, about the centre index ``D//2``:
    ``new[z] = old[(2 * (D//2) - z) % D]`` (for even ``D`` plane 0 maps onto itself; the
    mirror is exact on the grid and its own inverse)."""
    v = np.asarray(volume)
    d = v.shape[0]
    idx = (2 * (d // 2) - np.arange(d)) % d
    return v[idx]


def _grid_xyz(d: int) -> np.ndarray:
    """Centred coordinates ``(3, d**3)`` as ``(x, y, z)`` of the voxels in ``[z, y, x]`` order."""
    g = np.arange(d, dtype=np.float64) - d // 2
    z, y, x = np.meshgrid(g, g, g, indexing="ij")
    return np.stack([x.ravel(), y.ravel(), z.ravel()])


def _sample(volume: np.ndarray, xyz: np.ndarray, order: int) -> np.ndarray:
    """``volume`` at centred ``(x, y, z)`` points ``(3, n)``; zero outside."""
    c = volume.shape[0] // 2
    idx = xyz[::-1] + c
    return map_coordinates(volume, idx, order=order, mode="constant", cval=0.0, prefilter=order > 1)


def rotate_map(volume: np.ndarray, rotation, shift_px=(0.0, 0.0, 0.0), order: int = 3) -> np.ndarray:
    """``out(r) = volume(A.T @ (r - shift))``: ``volume`` rotated by the pose ``A`` about the
    centre ``D//2`` and moved by ``shift_px`` ``(x, y, z)`` pixels (spline ``order``, zero
    outside)."""
    v = np.asarray(volume, dtype=np.float64)
    d = v.shape[0]
    r = _grid_xyz(d) - np.asarray(shift_px, dtype=np.float64)[:, None]
    A = np.asarray(rotation, dtype=np.float64)
    return _sample(v, A.T @ r, order).reshape(v.shape).astype(np.float32)


def masked_ncc(a: np.ndarray, b: np.ndarray, mask: np.ndarray | None = None) -> float:
    """Normalised (Pearson) correlation of ``a`` and ``b`` weighted by ``mask`` (all voxels
    if ``None``)."""
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    w = np.ones_like(a) if mask is None else np.asarray(mask, dtype=np.float64)
    sw = w.sum()
    da = a - (w * a).sum() / sw
    db = b - (w * b).sum() / sw
    den = np.sqrt((w * da * da).sum() * (w * db * db).sum())
    return float((w * da * db).sum() / den) if den > 0 else 0.0


def _prepare(volume: np.ndarray, box: int, mask: np.ndarray) -> np.ndarray:
    """Crop to ``box``, zero-mean inside ``mask``, masked, unit norm."""
    v = fourier_crop(volume, box).astype(np.float64) if box < volume.shape[0] else \
        np.asarray(volume, dtype=np.float64)
    v = (v - (mask * v).sum() / mask.sum()) * mask
    n = np.linalg.norm(v)
    return v / n if n > 0 else v


def _parabolic(cm: float, c0: float, cp: float) -> float:
    den = cm - 2 * c0 + cp
    return float(np.clip(0.5 * (cm - cp) / den, -0.5, 0.5)) if den < 0 else 0.0


def _score_rotations(moving: np.ndarray, ref_ft: np.ndarray, rotations: np.ndarray,
                     max_shift: float, chunk: int = 256, subpixel: bool = False
                     ) -> tuple[np.ndarray, np.ndarray]:
    """For each rotation the best correlation over shifts ``|s| <= max_shift`` and that shift
    ``(x, y, z)`` (pixels). ``moving`` and the reference are masked, zero-mean, unit norm;
    ``ref_ft`` is the reference's plain ``rfftn``."""
    d = moving.shape[0]
    xyz = _grid_xyz(d)
    g = np.fft.fftfreq(d) * d                              # wrapped shift per index
    sz, sy, sx = np.meshgrid(g, g, g, indexing="ij")
    allowed = sx ** 2 + sy ** 2 + sz ** 2 <= max_shift ** 2
    scores = np.empty(len(rotations))
    shifts = np.zeros((len(rotations), 3))
    for start in range(0, len(rotations), chunk):
        R = rotations[start:start + chunk]
        pts = np.einsum("nji,jk->nik", R, xyz)             # A.T @ r for each rotation
        rot = _sample(moving, pts.transpose(1, 0, 2).reshape(3, -1), 1).reshape(len(R), d, d, d)
        norms = np.sqrt(np.einsum("nijk,nijk->n", rot, rot))
        cc = sfft.irfftn(np.conj(sfft.rfftn(rot, axes=(1, 2, 3), workers=-1)) * ref_ft,
                         s=(d, d, d), axes=(1, 2, 3), workers=-1)
        cc = np.where(allowed, cc, -np.inf).reshape(len(R), -1)
        best = np.argmax(cc, axis=1)
        scores[start:start + chunk] = cc[np.arange(len(R)), best] / np.maximum(norms, 1e-30)
        iz, iy, ix = np.unravel_index(best, (d, d, d))
        s = np.stack([g[ix], g[iy], g[iz]], axis=1)
        if subpixel:
            cc = cc.reshape(len(R), d, d, d)
            for n in range(len(R)):
                i = (iz[n], iy[n], ix[n])
                for ax, col in ((2, 0), (1, 1), (0, 2)):
                    lo, hi = list(i), list(i)
                    lo[ax] = (i[ax] - 1) % d
                    hi[ax] = (i[ax] + 1) % d
                    cm, cp = cc[n][tuple(lo)], cc[n][tuple(hi)]
                    if np.isfinite(cm) and np.isfinite(cp):
                        s[n, col] += _parabolic(cm, cc[n][i], cp)
        shifts[start:start + chunk] = s
    return scores, shifts


def _even(x: float) -> int:
    return max(2, int(2 * round(x / 2)))


@dataclass
class AlignmentResult:
    """Best rigid alignment of a map onto a reference: ``aligned = rotate_map(map, rotation,
    shift_px)``; ``correlation`` is the masked NCC of the low-passed maps at full size."""
    rotation: np.ndarray          # (3, 3) pose A
    shift_px: np.ndarray          # (3,) (x, y, z) pixels, full-size box
    correlation: float
    coarse_correlation: float     # best score on the global grid (small box)

    @property
    def euler_deg(self) -> np.ndarray:
        """The rotation as RELION ``(rot, tilt, psi)`` degrees."""
        return matrix_to_euler(self.rotation)


def _lowpassed_pair(volume: np.ndarray, reference: np.ndarray, pixel_size_angstrom: float,
                    lowpass_angstrom: float) -> tuple[np.ndarray, np.ndarray, float]:
    """Both maps (checked cubic, of one box) low-passed to ``lowpass_angstrom`` (never finer
    than 2 px), and that resolution."""
    vol = np.asarray(volume, dtype=np.float32)
    ref = np.asarray(reference, dtype=np.float32)
    if vol.shape != ref.shape or vol.ndim != 3 or len(set(vol.shape)) != 1:
        raise ValueError(f"maps must be cubic and of the same box: {vol.shape} vs {ref.shape}")
    res = max(float(lowpass_angstrom), 2.0 * pixel_size_angstrom)
    return lowpass(vol, res, pixel_size_angstrom), lowpass(ref, res, pixel_size_angstrom), res


def align_maps(volume: np.ndarray, reference: np.ndarray, pixel_size_angstrom: float,
               lowpass_angstrom: float = 20.0, max_shift_angstrom: float | None = None,
               n_candidates: int = 4, coarse_box_max: int = 32, fine_box_max: int = 48
               ) -> AlignmentResult:
    """Rotation and translation that best align ``volume`` onto ``reference`` (same cubic
    box, same pixel size); see the module docstring for the algorithm. Shifts up to
    ``max_shift_angstrom`` (default a quarter of the box) are searched."""
    vol_lp, ref_lp, res = _lowpassed_pair(volume, reference, pixel_size_angstrom, lowpass_angstrom)
    d = vol_lp.shape[0]
    max_shift_px = d / 4 if max_shift_angstrom is None else max_shift_angstrom / pixel_size_angstrom

    def stage(box: int):
        box = min(d, box)
        edge = max(1.0, box / 16)
        mask = soft_sphere_mask(box, box / 2 - edge - 1, edge).astype(np.float64)
        mov = _prepare(vol_lp, box, mask)
        rf = sfft.rfftn(_prepare(ref_lp, box, mask), workers=-1)
        return box, mov, rf

    # global search in a box where the cut-off is ~2 px
    box, mov, rf = stage(min(coarse_box_max, max(16, _even(d * pixel_size_angstrom / (res / 2)))))
    euler, step = healpix_grid(1)
    grid = euler_to_matrix(euler)
    scores, _ = _score_rotations(mov, rf, grid, max_shift_px * box / d)
    order = np.argsort(scores)[::-1]
    candidates: list[np.ndarray] = []
    for i in order:
        if all(geodesic_distance_deg(grid[i], c) > 2 * step for c in candidates):
            candidates.append(grid[i])
        if len(candidates) >= n_candidates:
            break
    coarse = float(scores[order[0]])

    # local refinement in a finer box
    box, mov, rf = stage(max(box, min(fine_box_max, _even(d / 2))))
    ms = max_shift_px * box / d
    best_rot: np.ndarray | None = None
    best_score = -np.inf
    for c in candidates:
        rots = local_grid(c, step, step / 3)
        sc, _ = _score_rotations(mov, rf, rots, ms)
        if sc.max() > best_score:
            best_score, best_rot = float(sc.max()), rots[int(np.argmax(sc))]
    assert best_rot is not None, "no finite score in the local search (NaN maps?)"
    for half in (step / 3, step / 9):
        rots = local_grid(best_rot, half, half / 3)
        sc, _ = _score_rotations(mov, rf, rots, ms)
        best_rot = rots[int(np.argmax(sc))]
    _, sh = _score_rotations(mov, rf, best_rot[None], ms, subpixel=True)
    shift = sh[0] * d / box

    # final score at full size on the low-passed maps
    edge = max(1.0, d / 16)
    mask = soft_sphere_mask(d, d / 2 - edge - 1, edge)
    corr = masked_ncc(rotate_map(vol_lp, best_rot, shift), ref_lp, mask)
    return AlignmentResult(best_rot, shift, corr, coarse)


def register_rotation(volume: np.ndarray, reference: np.ndarray, pixel_size_angstrom: float,
                      lowpass_angstrom: float, max_angle_deg: float = 12.0, max_shift_angstrom: float = 6.0,
                      precision_deg: float = 0.1, box_max: int = 48) -> tuple[np.ndarray, float]:
    """The small rotation ``A`` (within ``max_angle_deg`` of the identity, about the box
    centre) that best aligns ``volume`` onto ``reference`` (``rotate_map(volume, A, s)``,
    with the best shift ``s`` up to ``max_shift_angstrom``), and its normalised correlation.

    Both maps are low-passed to ``lowpass_angstrom``, Fourier-cropped to a box of at most
    ``box_max`` and masked by a soft sphere; local balls around the best rotation shrink by
    3 from ``max_angle_deg / 4`` steps down to ``precision_deg``. For measuring how far one
    map is turned from another of the same frame (two half maps, a map and its starting
    reference), where :func:`align_maps`'s global search is not needed."""
    vol_lp, ref_lp, res = _lowpassed_pair(volume, reference, pixel_size_angstrom, lowpass_angstrom)
    d = vol_lp.shape[0]
    box = min(d, max(16, min(box_max, _even(d * pixel_size_angstrom / (res / 3)))))
    edge = max(1.0, box / 16)
    mask = soft_sphere_mask(box, box / 2 - edge - 1, edge).astype(np.float64)
    mov = _prepare(vol_lp, box, mask)
    rf = sfft.rfftn(_prepare(ref_lp, box, mask), workers=-1)
    shift = max_shift_angstrom / pixel_size_angstrom * box / d
    best, half, score = np.eye(3), float(max_angle_deg), -np.inf
    while True:
        rots = local_grid(best, half, half / 4)
        sc, _ = _score_rotations(mov, rf, rots, shift)
        i = int(np.argmax(sc))
        best, score = rots[i], float(sc[i])
        if half / 4 <= precision_deg:
            return best, score
        half = max(half / 3, 1.5 * precision_deg)


@dataclass
class HandResult:
    """Alignment of a map and of its mirror :func:`mirror_z` onto a reference.
    ``verdict`` is ``"flipped"`` if the mirror correlates better, else ``"original"``."""
    original: AlignmentResult
    flipped: AlignmentResult

    @property
    def verdict(self) -> str:
        return "flipped" if self.flipped.correlation > self.original.correlation else "original"

    @property
    def margin(self) -> float:
        """The winning correlation minus the other (>= 0)."""
        return abs(self.flipped.correlation - self.original.correlation)

    @property
    def best(self) -> AlignmentResult:
        return self.flipped if self.verdict == "flipped" else self.original


def hand_test(volume: np.ndarray, reference: np.ndarray, pixel_size_angstrom: float,
              lowpass_angstrom: float = 20.0, **kwargs) -> HandResult:
    """:func:`align_maps` of ``volume`` and of ``mirror_z(volume)`` onto ``reference``.
    The output map of the better hand is ``rotate_map(mirror_z(volume) if flipped else
    volume, best.rotation, best.shift_px)``."""
    original = align_maps(volume, reference, pixel_size_angstrom, lowpass_angstrom, **kwargs)
    flipped = align_maps(mirror_z(volume), reference, pixel_size_angstrom, lowpass_angstrom,
                         **kwargs)
    return HandResult(original, flipped)
