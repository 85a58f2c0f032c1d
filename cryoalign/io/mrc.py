"""MRC maps and image stacks (via :mod:`mrcfile`). Arrays are indexed ``[z, y, x]``."""

from __future__ import annotations

import contextlib
import os
import tempfile
import warnings
from concurrent.futures import Future, ThreadPoolExecutor
from typing import Callable, Iterator, Sequence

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
    data = np.asarray(array)
    with float32_pieces(path, data.shape, voxel_size_angstrom, stack) as pieces:
        pieces.write(0, data)


#: The per-chunk moments the header statistics merge: (values, min, max, mean, sum of
#: squared deviations from the mean).
_Moments = tuple[int, float, float, float, float]

#: Values whose moments are taken at once.
_STATISTICS_CHUNK = 2 ** 18


def _chunk_moments(chunk: np.ndarray) -> _Moments:
    """The :data:`_Moments` of a flat float32 chunk (float64 sums)."""
    mean = chunk.mean(dtype=np.float64)
    centre = np.float32(mean)
    deviation = chunk - centre
    # squared deviations about the chunk's own mean (the float32 centre's offset removed)
    m2 = float(np.dot(deviation, deviation)) - chunk.size * float(mean - centre) ** 2
    return chunk.size, float(chunk.min()), float(chunk.max()), float(mean), m2


def _moments(flat: np.ndarray) -> list[_Moments]:
    return [_chunk_moments(flat[i:i + _STATISTICS_CHUNK]) for i in range(0, flat.size, _STATISTICS_CHUNK)]


def _merged_statistics(moments: Sequence[_Moments]) -> tuple[float, float, float, float]:
    """Minimum, maximum, mean and standard deviation of the chunks together (the MRC
    header's ``dmin``, ``dmax``, ``dmean``, ``rms``, as
    :meth:`mrcfile.mrcobject.MrcObject.update_header_stats` defines them; Chan et al.'s merge
    of the chunks' sums of squared deviations); mrcfile's "not set" values if empty."""
    count = sum(m[0] for m in moments)
    if count == 0:
        return 0.0, -1.0, -2.0, -1.0
    overall = sum(n * mean for n, _, _, mean, _ in moments) / count
    spread = sum(m2 + n * (mean - overall) ** 2 for n, _, _, mean, m2 in moments)
    return (min(m[1] for m in moments), max(m[2] for m in moments), overall,
            float(np.sqrt(max(spread, 0.0) / count)))


class Float32Pieces:
    """A float32 MRC file being written piece by piece (see :func:`float32_pieces`).

    :meth:`write` hands a piece to a background thread (file writes release the GIL, so
    the caller computes the next piece meanwhile; at most two pieces wait); the header
    statistics are taken from the pieces as they are written.
    """

    def __init__(self, path: str, shape: tuple[int, ...], voxel_size: float, stack: bool):
        with mrcfile.new_mmap(path, shape=shape, mrc_mode=2, overwrite=True) as m:
            m.set_image_stack() if stack else m.set_volume()
            m.voxel_size = voxel_size
            # a fixed label in place of mrcfile's creation time: equal data, equal bytes
            m.header.label[0] = b"Created by cryoalign"
            m.header.nlabl = 1
            self._header = m.header.copy()
            self._offset = int(m.header.nbytes + m.extended_header.nbytes)
        self.shape = tuple(shape)
        self._item_values = int(np.prod(self.shape[1:], dtype=np.int64))
        self._fd = os.open(path, os.O_RDWR)
        self._pool = ThreadPoolExecutor(max_workers=1)
        self._pending: list[Future] = []
        self._moments: dict[int, list[_Moments]] = {}

    def _put(self, start_value: int, flat: np.ndarray) -> None:
        data, position = memoryview(flat).cast("B"), self._offset + 4 * start_value
        while len(data):                             # a write may take fewer bytes
            written = os.pwrite(self._fd, data, position)
            data, position = data[written:], position + written
        self._moments[start_value] = _moments(flat)

    def write(self, first_item: int, items: np.ndarray) -> None:
        """Queue ``items`` ``(m, *shape[1:])`` for the file, from item ``first_item`` on."""
        flat = np.ascontiguousarray(items, dtype=np.float32).reshape(-1)
        if flat.size != len(items) * self._item_values or first_item + len(items) > self.shape[0]:
            raise ValueError(f"items {np.shape(items)} from {first_item}: outside the file's {self.shape}")
        while len(self._pending) >= 2:
            self._pending.pop(0).result()
        self._pending.append(self._pool.submit(self._put, first_item * self._item_values, flat))

    def _flush(self) -> None:
        for future in self._pending:
            future.result()
        self._pending.clear()

    def update_blocks(self, update: Callable[[int, np.ndarray], None], block_values: int,
                      threads: int = 1) -> None:
        """Read the file back in blocks of ``block_values`` values (C order), call
        ``update(block index, values)`` to change each in place, and write it back;
        ``threads`` blocks at a time. The statistics are taken again from the new values."""
        self._flush()
        total = int(np.prod(self.shape, dtype=np.int64))
        self._moments = {}

        def one(block: int) -> None:
            start = block * block_values
            values = np.empty(min(block_values, total - start), np.float32)
            if os.preadv(self._fd, [values.data], self._offset + 4 * start) != values.nbytes:
                raise OSError(f"short read of block {block}")
            update(block, values)
            self._put(start, values)

        with ThreadPoolExecutor(max_workers=max(1, threads)) as pool:
            list(pool.map(one, range(-(-total // block_values))))

    def finish(self) -> None:
        """Wait for the pieces and write the header with the data's statistics."""
        self._flush()
        moments = [m for start in sorted(self._moments) for m in self._moments[start]]
        if sum(m[0] for m in moments) != int(np.prod(self.shape, dtype=np.int64)):
            raise ValueError(f"{self.shape}: not every item was written")
        header = self._header
        header.dmin, header.dmax, header.dmean, header.rms = _merged_statistics(moments)
        if os.pwrite(self._fd, header.tobytes(), 0) != header.nbytes:
            raise OSError("short write of the MRC header")

    def close(self) -> None:
        self._pool.shutdown(wait=True)
        os.close(self._fd)


@contextlib.contextmanager
def float32_pieces(path: PathLike, shape: tuple[int, ...], voxel_size_angstrom: float,
                   stack: bool) -> Iterator[Float32Pieces]:
    """Write a float32 (mode 2) MRC image stack or volume of ``shape`` piece by piece, atomically.

    The pieces go to a temporary file beside ``path``, moved onto ``path`` once the block
    ends with every item written (its header statistics set); on an error the temporary file
    is removed and ``path`` is left as it was.
    """
    voxel = _check_voxel(path, voxel_size_angstrom)
    with atomic_target(path) as tmp:
        pieces = Float32Pieces(tmp, tuple(int(n) for n in shape), voxel, stack)
        try:
            yield pieces
            pieces.finish()
        finally:
            pieces.close()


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
