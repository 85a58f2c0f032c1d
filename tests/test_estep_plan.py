"""The per-iteration search plan: frequency marching and the coarse-to-fine chain."""

from __future__ import annotations

import numpy as np
import pytest

from cryoalign.refinement.config import RefineConfig
from cryoalign.refinement.estep import perturbation, posterior_weights
from cryoalign.refinement.plan import plan_iteration


def plan(global_now: bool, resolution: float):
    return plan_iteration(RefineConfig(), global_now, resolution, 64, 3.0)


def test_radius_follows_resolution_and_stops_at_nyquist():
    assert plan(True, 40.0).radius_shells == pytest.approx(64 * 3 / 40 + 4)
    assert plan(False, 6.0).radius_shells == 32                     # Nyquist: 64 px / 2
    assert plan(False, 20.0).radius_shells < plan(False, 10.0).radius_shells


def test_global_pass_then_halving_local_steps_down_to_the_finest():
    p = plan(True, 20.0)
    assert p.global_order == 2                                       # 15° = 60 / 2^2
    steps = [q.step_deg for q in p.local_passes]
    assert steps[0] == 7.5 and steps[-1] >= 0.94 * 0.99
    np.testing.assert_allclose(np.array(steps[:-1]) / np.array(steps[1:]), 2.0)
    # RELION's coarse-size rule for 15° and a 160 Å particle: 16.2 Å -> 11.8 shells
    assert p.global_radius_shells == pytest.approx(64 * 3 / (15 / 360 * np.pi * 160 / 1.2))
    local = plan(False, 8.0)
    assert local.global_order is None and local.local_passes[0].step_deg < 7.5
    assert local.local_passes[0].shift_radius_px > local.local_passes[1].shift_radius_px


def test_posterior_mean_widens_only_the_last_pass():
    usual = plan(False, 8.0)
    mean = plan_iteration(RefineConfig(), False, 8.0, 64, 3.0, posterior_mean=True)
    assert mean.posterior_mean and not usual.posterior_mean
    assert mean.local_passes[:-1] == usual.local_passes[:-1]
    last, before = mean.local_passes[-1], usual.local_passes[-1]
    assert last.step_deg == before.step_deg and last.half_width_deg == 4 * last.step_deg
    assert last.shift_step_px == before.shift_step_px and last.shift_radius_px == 3 * last.shift_step_px
    assert "posterior-mean" in mean.describe()


def test_perturbation_angle_bounded_and_reproducible():
    a = perturbation(np.random.default_rng([1, 2, 3]), 0.5)
    b = perturbation(np.random.default_rng([1, 2, 3]), 0.5)
    np.testing.assert_array_equal(a, b)
    angle = np.degrees(np.arccos((np.trace(a) - 1) / 2))
    assert 0 <= angle <= 0.5 + 1e-9


def test_posterior_weights_follow_the_profile_likelihood():
    w = posterior_weights(np.array([[10.0, 10.0, 9.0, -3.0]]))
    assert w.sum() == pytest.approx(1.0)
    assert w[0, 0] == pytest.approx(w[0, 1])
    assert w[0, 2] / w[0, 0] == pytest.approx(np.exp(0.5 * (81 - 100)))
    assert w[0, 3] / w[0, 0] == pytest.approx(np.exp(-50.0))           # s < 0 counts as 0
