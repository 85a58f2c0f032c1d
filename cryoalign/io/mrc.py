"""MRC maps and image stacks (via :mod:`mrcfile`). Arrays are indexed ``[z, y, x]``."""

from __future__ import annotations

import contextlib
import os
import tempfile
import warnings
from typing import Iterator, Sequence

import mrcfile
import numpy as np

from .errors import InputError

PathLike = str | os.PathLike


@contextlib.contextmanager
def atomic_target(path: PathLike) -> Iterator[str]:
    """Yield a temporary path in ``path``'s folder; on success move it onto ``path``."""
    path = os.fspath(path)
    folder = os.path.dirname(os.path.abspath(path))
    fd, tmp = tempfile.mkstemp(dir=folder, prefix="." + os.path.basename(path) + ".",
                               suffix=".tmp")
    os.close(fd)
    try:
        yield tmp
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            os.remove(tmp)
        raise


def _open(path: PathLike, *, mmap: bool = False, header_only: bool = False):
    """Open an MRC file read-only, turning every failure into :class:`InputError`."""
    if not os.path.isfile(path):
        raise InputError.at(path, "file", "an existing MRC file", where="not found")
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            if mmap:
                return mrcfile.mmap(path, mode="r", permissive=False)
            return mrcfile.open(path, mode="r", permissive=False, header_only=header_only)
    except (ValueError, OSError, EOFError, OverflowError, MemoryError) as e:
        mismatch = _size_mismatch(path)
        if mismatch is not None:
            expected, size, layout = mismatch
            raise InputError.at(path, "file size vs header", f"{expected} bytes ({layout})",
                                where=f"the file has {size} bytes: truncated, or a wrong "
                                "header") from e
        raise InputError.at(path, "file", "a readable, complete MRC file", where=str(e)) from e


_MODE_BYTES = {0: 1, 1: 2, 2: 4, 3: 4, 4: 8, 6: 2, 12: 2}


def _size_mismatch(path: PathLike) -> tuple[int, int, str] | None:
    """``(bytes the header implies, bytes in the file, the layout)`` when the file's size
    disagrees with its header (dimensions, mode, extended header size); None when it
    agrees or the header is not an MRC header."""
    try:
        size = os.path.getsize(path)
        with open(path, "rb") as f:
            head = f.read(1024)
        if len(head) < 1024:
            return 1024, size, "at least the 1024-byte MRC header"
        nx, ny, nz, mode = (int(v) for v in np.frombuffer(head[:16], dtype="<i4"))
        nsymbt = int(np.frombuffer(head[92:96], dtype="<i4")[0])
    except (OSError, ValueError):
        return None
    if head[208:211] != b"MAP" or mode not in _MODE_BYTES:
        return None
    expected = 1024 + nsymbt + nx * ny * nz * _MODE_BYTES[mode]
    if expected == size:
        return None
    return expected, size, (f"1024 + extended header {nsymbt} + nx*ny*nz {nx}*{ny}*{nz} "
                            f"* {_MODE_BYTES[mode]} (mode {mode})")


def _voxel_size(mrc, path: PathLike) -> float:
    vs = mrc.voxel_size
    sizes = np.array([float(vs.x), float(vs.y), float(vs.z)])
    if not np.all(np.isfinite(sizes)) or np.any(sizes < 0):
        raise InputError.at(path, "header voxel size", "finite, >= 0", got=tuple(sizes))
    return float(sizes[0])


def header_info(path: PathLike) -> tuple[tuple[int, int, int], float]:
    """``((nz, ny, nx), voxel_size_angstrom)`` from the header only (x voxel size)."""
    with _open(path, header_only=True) as m:
        h = m.header
        return (int(h.nz), int(h.ny), int(h.nx)), float(m.voxel_size.x)


def read_map(path: PathLike) -> tuple[np.ndarray, float]:
    """Read a cubic map: ``(volume float32 (D, D, D) [z, y, x], voxel_size_angstrom)``.

    Raises :class:`InputError` for a missing or unreadable file, a map that is not 3D,
    not cubic, of odd box, anisotropic voxels, or non-finite values. A zero voxel size
    (unset header) is returned as ``0.0``; callers decide what to do with it.
    """
    with _open(path) as m:
        data = m.data
        if data is None or data.ndim != 3:
            raise InputError.at(path, "shape", "a 3D map",
                                got=None if data is None else tuple(data.shape))
        if np.iscomplexobj(data):
            raise InputError.at(path, "mode", "a real-valued map", got=int(m.header.mode))
        order = [int(m.header.maps), int(m.header.mapr), int(m.header.mapc)]
        voxel = _voxel_size(m, path)
        vs = m.voxel_size
        if not np.allclose([vs.y, vs.z], vs.x, rtol=1e-3):
            raise InputError.at(path, "voxel size", "isotropic voxels",
                                got=(float(vs.x), float(vs.y), float(vs.z)))
        vol = np.array(data, dtype=np.float32)
    if sorted(order) != [1, 2, 3]:
        raise InputError.at(path, "mapc/mapr/maps", "a permutation of 1, 2, 3",
                            got=tuple(order[::-1]))
    if order != [3, 2, 1]:  # file axes (slow..fast) -> [z, y, x]
        vol = np.ascontiguousarray(vol.transpose([order.index(3), order.index(2),
                                                  order.index(1)]))
    d = vol.shape[0]
    if vol.shape != (d, d, d):
        raise InputError.at(path, "shape", "a cubic map (D, D, D)", got=tuple(vol.shape))
    if d % 2:
        raise InputError.at(path, "box size", "an even box", got=d)
    if not np.all(np.isfinite(vol)):
        bad = int(np.count_nonzero(~np.isfinite(vol)))
        raise InputError.at(path, "values", "finite voxel values",
                            where=f"{bad} NaN/Inf voxels")
    return vol, voxel


def _check_voxel(path: PathLike, voxel_size_angstrom: float) -> float:
    v = float(voxel_size_angstrom)
    if not np.isfinite(v) or v < 0:
        raise InputError.at(path, "voxel_size_angstrom", "a finite number >= 0", got=v)
    return v


def write_map(path: PathLike, volume: np.ndarray, voxel_size_angstrom: float) -> None:
    """Atomically write a 3D ``volume`` ``[z, y, x]`` as float32 (mode 2), ispg 1."""
    vol = np.asarray(volume)
    if vol.ndim != 3:
        raise InputError.at(path, "volume", "a 3D array", got=tuple(vol.shape))
    _write_float32(path, vol, voxel_size_angstrom, stack=False)


def _write_float32(path: PathLike, array: np.ndarray, voxel_size_angstrom: float,
                   stack: bool) -> None:
    """Atomically write ``array`` as float32 (mode 2), as an image stack or a volume."""
    v = _check_voxel(path, voxel_size_angstrom)
    data = np.ascontiguousarray(array, dtype=np.float32)
    with atomic_target(path) as tmp:
        # mrcfile writes the header (sized for the data, native byte order); the data go in
        # with one plain write, faster than through the memory map or mrcfile's statistics
        with mrcfile.new_mmap(tmp, shape=data.shape, mrc_mode=2, overwrite=True) as m:
            m.set_image_stack() if stack else m.set_volume()
            m.header.dmin, m.header.dmax, m.header.dmean, m.header.rms = data_statistics(data)
            m.voxel_size = v
            # a fixed label in place of mrcfile's creation time: equal data, equal bytes
            m.header.label[0] = b"Created by cryoalign"
            m.header.nlabl = 1
            offset = m.header.nbytes + m.extended_header.nbytes
        with open(tmp, "r+b") as f:
            f.seek(offset)
            f.write(data.data)                          # C-contiguous float32


def data_statistics(data: np.ndarray) -> tuple[float, float, float, float]:
    """Minimum, maximum, mean and standard deviation of float32 ``data`` (the MRC header's
    ``dmin``, ``dmax``, ``dmean``, ``rms``, as :meth:`mrcfile.mrcobject.MrcObject.update_header_stats`
    defines them), chunk by chunk: no whole-array temporaries."""
    flat = data.reshape(-1)
    if flat.size == 0:
        return 0.0, -1.0, -2.0, -1.0                   # mrcfile's "not set" values
    low, high, total, shifted = np.inf, -np.inf, 0.0, []
    for start in range(0, flat.size, _STATISTICS_CHUNK):
        chunk = flat[start:start + _STATISTICS_CHUNK]
        low, high = min(low, float(chunk.min())), max(high, float(chunk.max()))
        mean = chunk.mean(dtype=np.float64)
        centre = np.float32(mean)
        deviation = chunk - centre
        # squared deviations about the chunk's own mean (the float32 centre's offset removed)
        shifted.append((chunk.size, float(mean), float(np.dot(deviation, deviation))
                        - chunk.size * float(mean - centre) ** 2))
        total += float(mean) * chunk.size
    overall = total / flat.size
    # Chan et al.'s merge of the chunks' sums of squared deviations
    spread = sum(m2 + n * (mean - overall) ** 2 for n, mean, m2 in shifted)
    return low, high, overall, float(np.sqrt(max(spread, 0.0) / flat.size))


_STATISTICS_CHUNK = 2 ** 18


def write_stack(path: PathLike, stack: np.ndarray, voxel_size_angstrom: float) -> None:
    """Atomically write 2D images ``stack`` (N, D, D) as a float32 ``.mrcs`` (ispg 0).

    The header voxel size is set (RELION reads the pixel size from it). For 3D
    subtomograms write one map per particle with :func:`write_map`.
    """
    if not os.fspath(path).endswith(".mrcs"):
        raise InputError.at(path, "file name", "a .mrcs suffix (RELION reads .mrc as a map)")
    arr = np.asarray(stack)
    if arr.ndim != 3:
        raise InputError.at(path, "stack", "an (N, D, D) array (use write_map for 3D)",
                            got=tuple(arr.shape))
    _write_float32(path, arr, voxel_size_angstrom, stack=True)


class MrcStack:
    """A read-only memory-mapped image stack, indexable like an array ``(N, D, D)``.

    A single-image file is presented as ``(1, D, D)``. Use as a context manager or call
    :meth:`close`; arrays taken from it are copies only if you copy them.
    """

    def __init__(self, path: PathLike):
        self.path = os.fspath(path)
        self._mrc = _open(path, mmap=True)
        data = self._mrc.data
        if data is None or data.ndim not in (2, 3):
            shape = None if data is None else tuple(data.shape)
            self._mrc.close()
            raise InputError.at(path, "shape", "an image stack (N, D, D)", got=shape)
        if data.ndim == 3 and data.shape[0] == 0:
            self._mrc.close()
            raise InputError.at(path, "nz (number of images)", "at least one image",
                                got=0, where="empty stack")
        if data.shape[-1] != data.shape[-2]:
            self._mrc.close()
            raise InputError.at(path, "nx, ny", "square images (D, D)",
                                got=tuple(data.shape[-2:][::-1]))
        self.data: np.ndarray = data[None] if data.ndim == 2 else data
        self.voxel_size_angstrom: float = float(self._mrc.voxel_size.x)

    @property
    def shape(self) -> tuple[int, int, int]:
        return tuple(self.data.shape)

    def __len__(self) -> int:
        return self.data.shape[0]

    def __getitem__(self, index):
        return self.data[index]

    def __array__(self, dtype=None, copy=None):
        return np.asarray(self.data, dtype=dtype)

    def close(self) -> None:
        self.data = None
        self._mrc.close()

    def __enter__(self) -> "MrcStack":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def open_stack(path: PathLike) -> MrcStack:
    """Memory-map an MRC stack read-only (``mrcfile.mmap``, mode 'r'); see :class:`MrcStack`."""
    return MrcStack(path)


def contiguous_runs(sorted_unique: np.ndarray) -> list[tuple[int, int]]:
    """Split sorted unique integers into ``[(start, stop), ...]`` runs of consecutive values."""
    idx = np.asarray(sorted_unique, dtype=np.int64)
    if idx.size == 0:
        return []
    breaks = np.flatnonzero(np.diff(idx) != 1) + 1
    starts = np.concatenate([[0], breaks])
    stops = np.concatenate([breaks, [idx.size]])
    return [(int(idx[a]), int(idx[b - 1]) + 1) for a, b in zip(starts, stops)]


def read_from_stack(stack: MrcStack, indices: Sequence[int]) -> np.ndarray:
    """Images ``indices`` (zero-based, any order) of an open stack: float32 (n, D, D)."""
    idx = np.asarray(indices, dtype=np.int64).reshape(-1)
    n = len(stack)
    bad = idx[(idx < 0) | (idx >= n)]
    if bad.size:
        raise InputError.at(stack.path, "image index", f"0 <= index < {n} (stack length {n})",
                            got=int(bad[0]))
    uniq, inverse = np.unique(idx, return_inverse=True)
    out = np.empty((uniq.size,) + stack.shape[1:], dtype=np.float32)
    pos = 0
    for start, stop in contiguous_runs(uniq):
        out[pos:pos + stop - start] = stack.data[start:stop]
        pos += stop - start
    return out if np.array_equal(uniq, idx) else out[inverse.reshape(-1)]


def read_images(path: PathLike, indices_zero_based: Sequence[int]) -> np.ndarray:
    """Read images ``indices_zero_based`` of the stack at ``path``: float32 (n, D, D).

    Contiguous runs of indices are read as slices. Raises :class:`InputError` naming the
    file, the index and the stack length for an index past the end.
    """
    with open_stack(path) as s:
        return read_from_stack(s, indices_zero_based)
