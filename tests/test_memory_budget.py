"""--memory-budget: chunk sizes from the working-set model, and the option end to end."""

from __future__ import annotations

import pytest

from cryoalign.refinement.config import RefineConfig
from cryoalign.refinement.memory import (
    MAX_CHUNK,
    bytes_per_particle,
    chunk_size_for_budget,
    estep_base_bytes,
    mstep_bytes,
)

GIB = 2 ** 30


def budget_for(chunk: int, config: RefineConfig, box: int, pixel: float) -> float:
    """A budget whose E-step fits ``chunk`` particles and a half more (and the M-step)."""
    base, each = estep_base_bytes(config, box, pixel, 2), bytes_per_particle(config, box, pixel, 2)
    assert base + chunk * each > mstep_bytes(config, box, pixel, 2)
    return base + (chunk + 0.5) * each


def test_the_chunk_fills_the_budget_left_after_the_fixed_part():
    config = RefineConfig()
    assert chunk_size_for_budget(budget_for(400, config, 64, 3.0), config, 64, 3.0, 2) == 400
    # below the M-step's fixed peak no chunk size helps
    with pytest.raises(ValueError, match="too small"):
        chunk_size_for_budget(mstep_bytes(config, 64, 3.0, 2) - 1, config, 64, 3.0, 2)
    assert chunk_size_for_budget(100 * GIB, config, 64, 3.0, 2) == MAX_CHUNK


def test_bigger_particles_and_subtomograms_take_more_memory():
    config = RefineConfig()
    for cost in (mstep_bytes, estep_base_bytes, bytes_per_particle):
        sizes = [cost(config, d, 3.0, 2) for d in (64, 96, 128)]
        assert sizes[0] < sizes[1] < sizes[2], cost.__name__
    # a particle's 3D volume and spectra outweigh its image by about the box size
    assert bytes_per_particle(config, 64, 3.0, 3) > 30 * bytes_per_particle(config, 64, 3.0, 2)
    subtomograms = chunk_size_for_budget(2 * GIB, config, 64, 3.0, 3)
    assert subtomograms < chunk_size_for_budget(2 * GIB, config, 64, 3.0, 2) / 10
    # one accumulator per half whatever the number of insertion threads
    assert mstep_bytes(RefineConfig(threads=4), 64, 3.0, 2) == mstep_bytes(config, 64, 3.0, 2)


def test_a_budget_below_one_particle_names_the_smallest_that_fits():
    config = RefineConfig()
    with pytest.raises(ValueError, match=r"too small for a 64-px image refinement: expected at least"):
        chunk_size_for_budget(0.1 * GIB, config, 64, 3.0, 2)


def test_refine_with_a_memory_budget_logs_and_uses_its_chunk_size(tmp_path, cftr_map):
    from cryoalign.cli.main import main as cli
    from cryoalign.fourier.filters import fourier_crop, lowpass
    from cryoalign.io.mrc import write_map
    volume, pixel = cftr_map
    small = fourier_crop(volume, 32)
    write_map(tmp_path / "start.mrc", lowpass(small, 40.0, 2 * pixel), 2 * pixel)
    write_map(tmp_path / "truth.mrc", small, 2 * pixel)
    assert cli(["simulate", "spa", "--map", str(tmp_path / "truth.mrc"), "--out",
                str(tmp_path / "sim"), "--n", "60", "--snr", "0.5", "--seed", "2"]) == 0
    config = RefineConfig(diameter_angstrom=170, max_shift_px=2)
    budget = budget_for(250, config, 32, 2 * pixel)
    run = ["refine", "--particles", str(tmp_path / "sim" / "particles.star"), "--reference",
           str(tmp_path / "start.mrc"), "--out", str(tmp_path / "run"), "--diameter", "170",
           "--shift-range", "2", "--max-iter", "1", "--memory-budget", str(budget / GIB)]
    assert cli(run) == 0
    assert "chunks of 250 particles" in (tmp_path / "run" / "run.log").read_text()
    assert cli(run[:-1] + ["0.05", "--out", str(tmp_path / "small")]) == 2
