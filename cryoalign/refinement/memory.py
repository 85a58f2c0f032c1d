"""The chunk size that keeps a refinement inside a memory budget (``--memory-budget``).

A run's peak memory is a fixed part plus ``chunk size x`` what one particle of a chunk
holds, whatever the number of particles (they are streamed from memory-mapped stacks):

- fixed: the interpreter with its libraries (``RUNTIME_BYTES``, measured), both halves'
  references and search setups (padded transforms, global grid projections), and the
  larger of the M-step's accumulators and map reconstruction at Nyquist (subtomograms are inserted
  in blocks of at most :data:`cryoalign.refinement.particle_data.INSERT_BYTES`) and the E-step's
  transform preparation;
- per particle of an E-step chunk: its image or volume, spectrum and Fourier weights, its
  score factors (one copy per kept global candidate), and the larger of the global pass
  (shifted rows, one block of cross terms) and a local pass (its candidates' projections).

The byte counts follow the arrays the code allocates (float32 images, complex128 FFTs,
complex64 score factors); ``benchmarks/bench_memory.py`` measures peak RSS against the
budget.
"""

from __future__ import annotations

import numpy as np

from cryoalign.align.search import LOCAL_BLOCK_COEFFICIENTS, shift_grid
from cryoalign.errors import InputError
from cryoalign.refinement.config import RefineConfig
from cryoalign.refinement.particle_data import INSERT_BYTES
from cryoalign.refinement.plan import plan_iteration

#: Resident size of the interpreter with numpy, scipy, numba (its compiled kernels loaded),
#: mrcfile and matplotlib, and the particles' table read (measured: 212-233 MiB at 64 px).
RUNTIME_BYTES = 300 * 2 ** 20          # 260 MiB measured + 40 MiB margin

#: Measured over counted bytes per particle (``benchmarks/bench_memory.py``): 64-px images
#: 0.31 MiB measured, 0.44 counted (kept: 1); 32-px subtomograms 5.3 MiB measured, 1.98
#: counted (their weight volumes, coverage energies and FFT temporaries: x 3).
PER_PARTICLE_CALIBRATION = {2: 1.0, 3: 3.0}

#: Orientations scored per block in the global search (its ``block`` argument).
GLOBAL_BLOCK = 1024

#: Chunks stay at most this large, so progress bars and dask workers get several of them.
MAX_CHUNK = 2048


def _coefficients(radius: float, ndim: int) -> float:
    """Half-space Fourier coefficients within ``radius`` shells."""
    return 0.5 * np.pi * radius ** 2 if ndim == 2 else 2.0 / 3.0 * np.pi * radius ** 3


def _global_grid(config: RefineConfig, box_size: int, pixel_size_angstrom: float,
                 ndim: int) -> tuple[int, int, float]:
    """(orientations, origins, coefficients) of the largest global pass: the plan of a
    global iteration at Nyquist (:func:`cryoalign.refinement.plan.plan_iteration`)."""
    if config.global_iterations == 0:
        return 0, 0, 0.0
    plan = plan_iteration(config, True, 2 * pixel_size_angstrom, box_size, pixel_size_angstrom)
    origins = len(shift_grid(config.max_shift_px, config.shift_step_px, ndim))
    assert plan.global_order is not None                   # a global plan has a grid
    return (72 * 8 ** plan.global_order, origins,          # HEALPix: 12 x 6 x 8^order
            _coefficients(plan.global_radius_shells, ndim))


def _setups_bytes(config: RefineConfig, box_size: int, pixel_size_angstrom: float, ndim: int) -> float:
    """Both halves' search setups, held through the iteration: padded reference
    transforms (complex64) and the global grid's projections with their powers."""
    dp = config.pad * box_size
    orientations, _, coefficients = _global_grid(config, box_size, pixel_size_angstrom, ndim)
    return 2 * dp ** 3 * 8 + 2 * orientations * coefficients * 12


def mstep_bytes(config: RefineConfig, box_size: int, pixel_size_angstrom: float, ndim: int) -> float:
    """Peak of the M-step (bytes) at Nyquist (the final iteration; earlier ones insert to
    their resolution, on a smaller grid), which depends neither on the chunk size nor on
    the thread count: both halves' accumulators (complex128 data + float64 weights, one
    grid each) and their sum for the full map, and one map reconstruction (shell indices,
    the filtered spectrum and the cropped inverse's stages, complex64), beside the E-step's
    setups, which are still held."""
    d, dp = box_size, config.pad * box_size
    half_grid = dp ** 2 * (dp // 2 + 1)
    accumulators = half_grid * 24 * 3
    reconstruction = half_grid * 48
    insertion = INSERT_BYTES if ndim == 3 else 0       # subtomograms go in blocks of this
    return (RUNTIME_BYTES + 6 * d ** 3 * 4 + _setups_bytes(config, box_size, pixel_size_angstrom, ndim)
            + accumulators + reconstruction + insertion)


def estep_base_bytes(config: RefineConfig, box_size: int, pixel_size_angstrom: float,
                     ndim: int) -> float:
    """The E-step's peak before its chunk data (bytes): the setups, a transform being
    prepared (its last axis's zero-padded input and transform, complex64) and a local
    pass's block at its limit (:data:`cryoalign.align.search.LOCAL_BLOCK_COEFFICIENTS`
    projected coefficients with their powers and products)."""
    dp = config.pad * box_size
    return (RUNTIME_BYTES + 6 * box_size ** 3 * 4 + _setups_bytes(config, box_size, pixel_size_angstrom, ndim)
            + 2 * dp ** 3 * 8 + LOCAL_BLOCK_COEFFICIENTS * 16)


def bytes_per_particle(config: RefineConfig, box_size: int, pixel_size_angstrom: float,
                       ndim: int) -> float:
    """What one more particle in an E-step chunk adds to the peak (bytes): its data
    (image or volume and masked copy, float32; spectrum, complex128, and its complex64
    copy; Fourier weights), its score factors at the full radius for each kept global
    candidate, and the global pass's shifted rows and one block of cross terms, times
    ``PER_PARTICLE_CALIBRATION``."""
    d = box_size
    voxels = d ** ndim
    half = d ** (ndim - 1) * (d // 2 + 1)
    data = voxels * 4 * 2 + half * (16 + 8) + half * 4
    _, origins, g_coefficients = _global_grid(config, box_size, pixel_size_angstrom, ndim)
    terms = _coefficients(d // 2, ndim) * 16 * (1 + config.top_k)
    global_pass = origins * 2 * g_coefficients * 4 + GLOBAL_BLOCK * origins * 4
    return PER_PARTICLE_CALIBRATION[ndim] * (data + terms + global_pass)


def chunk_size_for_budget(budget_bytes: float, config: RefineConfig, box_size: int,
                          pixel_size_angstrom: float, ndim: int) -> int:
    """The largest E-step chunk (at most ``MAX_CHUNK``) whose working set fits in
    ``budget_bytes``.

    Raises ``ValueError`` naming the smallest budget that fits one particle."""
    mstep = mstep_bytes(config, box_size, pixel_size_angstrom, ndim)
    base = estep_base_bytes(config, box_size, pixel_size_angstrom, ndim)
    each = bytes_per_particle(config, box_size, pixel_size_angstrom, ndim)
    chunk = int((budget_bytes - base) // each)
    if chunk < 1 or budget_bytes < mstep:
        need = max(mstep, base + each)
        raise InputError(f"memory budget {budget_bytes / 2 ** 30:.2f} GiB is too small for a "
                         f"{box_size}-px {'image' if ndim == 2 else 'subtomogram'} refinement: "
                         f"expected at least {need / 2 ** 30:.2f} GiB")
    return min(chunk, MAX_CHUNK)
