"""The dask.distributed backend: the same poses and maps in process and on 2 workers.

Measured on this dataset (300 particles, 32 px, 2 iterations): poses and maps identical
bit for bit between in process, 1 and 2 dask workers. The M-step's grouped sums differ
from the one-pass sum by float64 rounding only (relative <= 1e-12 asserted here; the
float32 maps came out identical); docs/distributed.md.
"""

from __future__ import annotations

import numpy as np
import pytest

from cryoalign.cli.main import main as cli
from cryoalign.io.mrc import read_map
from cryoalign.io.relion import read_particles
from cryoalign.io.rundir import load_state

ARGS = ["--diameter", "170", "--shift-range", "2", "--chunk-size", "50", "--max-iter", "2",
        "--angular-step", "30", "--global-iterations", "1"]
MAP_RTOL = 1e-5          # the stated tolerance of maps across worker counts (max |diff| / max |map|)


@pytest.fixture(scope="module")
def dataset(cftr_refine_dataset):
    """300 particles of CFTR at 32 px (6 Å/px), SNR 0.5, and a 40 Å start."""
    return cftr_refine_dataset(300)


def refine(folder, out, *extra):
    return cli(["refine", "--particles", str(folder / "sim" / "particles.star"), "--reference",
                str(folder / "start.mrc"), "--out", str(out)] + ARGS + list(extra))


def test_two_dask_workers_give_the_in_process_poses_and_maps(dataset, tmp_path):
    from dask.distributed import LocalCluster
    serial, dask2 = tmp_path / "serial", tmp_path / "dask2"
    assert refine(dataset, serial) == 0
    assert refine(dataset, dask2, "--workers", "2") == 0
    assert "dask (LocalCluster, 2 workers)" in (dask2 / "run.log").read_text()
    for it in ("it_001", "it_002"):
        a = load_state(serial / "iterations" / it / "state.npz")
        b = load_state(dask2 / "iterations" / it / "state.npz")
        np.testing.assert_array_equal(a.rotations, b.rotations)
        np.testing.assert_array_equal(a.origins_px, b.origins_px)
        np.testing.assert_array_equal(a.scores, b.scores)
        scale = np.abs(a.references).max()
        assert np.abs(a.references - b.references).max() <= MAP_RTOL * scale
    for name in ("map.mrc", "half1.mrc", "half2.mrc"):
        ma, mb = read_map(serial / name)[0], read_map(dask2 / name)[0]
        assert np.abs(ma - mb).max() <= MAP_RTOL * np.abs(ma).max(), name
    sa, sb = read_particles(serial / "particles.star"), read_particles(dask2 / "particles.star")
    np.testing.assert_array_equal(sa.euler_deg, sb.euler_deg)
    # worker count and scheduler are resume-neutral: continue on an existing 1-worker cluster
    with LocalCluster(n_workers=1, threads_per_worker=1, dashboard_address=None) as cluster:
        assert refine(dataset, dask2, "--max-iter", "3", "--continue",
                      "--scheduler", cluster.scheduler_address) == 0
    assert "continuing after iteration 2" in (dask2 / "run.log").read_text()


def test_grouped_m_step_sums_differ_from_one_pass_by_rounding_only(dataset):
    from cryoalign.geometry.rotations import euler_to_matrix
    from cryoalign.reconstruct.pipeline import ReconstructConfig
    from cryoalign.refinement.backend import SerialBackend, add_accumulators, groups, mstep_task, tree_sum
    from cryoalign.refinement.config import RefineConfig
    from cryoalign.runs.inputs import particle_data
    from cryoalign.types import WeightedPoses
    particles = read_particles(dataset / "sim" / "particles.star")
    model = particle_data(particles, RefineConfig(diameter_angstrom=170))
    idx = np.arange(150)
    poses = WeightedPoses(euler_to_matrix(particles.euler_deg[idx])[:, None],
                          particles.origins_angstrom[idx, None] / particles.pixel_size_angstrom,
                          np.ones((150, 1)))
    conf = ReconstructConfig(chunk_size=50)
    whole = model.accumulate(idx, poses, conf)
    items = [(idx[sl], WeightedPoses(poses.rotations[sl], poses.origins_px[sl], poses.weights[sl]))
             for sl in groups(idx, 40)]
    backend = SerialBackend(40)
    parts = backend.map(mstep_task, items, model, conf)
    summed = backend.sum_accumulators(parts)
    assert len(parts) == 4
    for x, y in ((whole.data, summed.data), (whole.weight, summed.weight)):
        assert np.abs(x - y).max() <= 1e-12 * np.abs(x).max()
    # the tree is fixed by the number of groups: summing again gives the same bits
    again = tree_sum([mstep_task(i, model, conf) for i in items], add_accumulators)
    np.testing.assert_array_equal(again.data, summed.data)


def test_workers_and_scheduler_exclude_each_other(dataset, tmp_path, capsys):
    with pytest.raises(SystemExit):
        refine(dataset, tmp_path / "x", "--workers", "2", "--scheduler", "tcp://127.0.0.1:1")
    assert refine(dataset, tmp_path / "y", "--workers", "0") == 2
    assert "--workers 0" in capsys.readouterr().err
