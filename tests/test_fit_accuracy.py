"""Accuracy of fit_lumitexels on synthetic lumitexels with known parameters (issue 4 targets)."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.fit import FitFlags, fit_lumitexels
from pipeline.fit.metrics import parameter_errors, summary
from pipeline.fit.synthetic import synthetic_set


@pytest.fixture(scope="module")
def gt_clean(gt_rig):
    data = synthetic_set(gt_rig, 160, seed=11)
    return data, fit_lumitexels(gt_rig, data.lumitexels, data.positions)


def test_noise_free_targets_kang2018_gt(gt_clean) -> None:
    data, result = gt_clean
    s = summary(parameter_errors(data.truth, result.arrays()), data.truth["rho_s"], data.visible)
    assert s["median_normal_deg"] <= 0.5
    assert s["median_alpha_rel"] <= 0.03
    assert s["median_rho_d_abs"] <= 0.01
    assert s["median_tangent_deg"] <= 1.0
    assert np.median(result.residual[data.visible]) < 1e-3


def test_every_point_is_finite_and_flagged_consistently(gt_clean) -> None:
    data, r = gt_clean
    for name, a in r.arrays().items():
        assert np.all(np.isfinite(a)), name
    np.testing.assert_allclose(np.linalg.norm(r.normal, axis=1), 1.0, atol=1e-5)
    np.testing.assert_allclose(np.linalg.norm(r.tangent, axis=1), 1.0, atol=1e-5)
    assert np.all(np.abs(np.sum(r.normal * r.tangent, axis=1)) < 1e-4)
    assert np.all(r.normal[:, 2] > 0)
    assert np.all(r.alpha_x >= r.alpha_y)  # canonical form
    assert np.all(r.rho_d >= 0) and np.all(r.rho_s >= 0)
    dark = (r.flags & FitFlags.DARK) > 0
    assert np.array_equal(dark, ~data.visible)  # all-zero lumitexels and only those
    assert np.all(r.rho_d[dark] == 0)


def test_one_percent_noise_kang2018_gt(gt_rig) -> None:
    data = synthetic_set(gt_rig, 160, seed=12, noise=0.01)
    r = fit_lumitexels(gt_rig, data.lumitexels, data.positions)
    s = summary(parameter_errors(data.truth, r.arrays()), data.truth["rho_s"], data.visible)
    # measured about 0.02 deg, 4 %, 1e-4 (docs/fitting.md): regressions, not targets
    assert s["median_normal_deg"] <= 0.1
    assert s["median_alpha_rel"] <= 0.10
    assert s["median_rho_d_abs"] <= 0.002
    # the residual then is the noise: ~1 %
    assert 0.005 < np.median(r.residual[data.visible]) < 0.02


def test_mini_rig_noise_free(mini_rig) -> None:
    data = synthetic_set(mini_rig, 200, seed=13)
    r = fit_lumitexels(mini_rig, data.lumitexels, data.positions)
    s = summary(parameter_errors(data.truth, r.arrays()), data.truth["rho_s"], data.visible)
    assert s["median_normal_deg"] <= 0.5
    assert s["median_alpha_rel"] <= 0.03
    assert s["median_rho_d_abs"] <= 0.01
