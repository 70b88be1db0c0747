"""Per-point confidence from the fit's Jacobian: it predicts the scatter of repeated noisy fits."""

from __future__ import annotations

import numpy as np
import pytest
import torch

REPLICATES = 120
NOISE = 0.01  # relative, as the reconstruction assumes by default


def _truth(n: int):
    from pipeline.fit.fitter import FitResult

    normal = np.array([0.2, -0.1, 1.0])
    normal /= np.linalg.norm(normal)
    tangent = np.cross([0.0, 1.0, 0.0], normal)
    tangent /= np.linalg.norm(tangent)
    rep = lambda v: np.repeat(np.asarray(v, np.float64)[None], n, axis=0)  # noqa: E731
    return FitResult(rep(normal), rep(tangent), np.full(n, 0.3), np.full(n, 0.15), rep([0.4] * 3),
                     rep([0.7] * 3), np.zeros(n), np.zeros(n, np.uint32), np.zeros(n, np.int32))


def _measure(rig, fit, patterns, positions):
    from pipeline.physics.lumitexel import RigTensors, render_lumitexels

    rt = RigTensors.from_rig(rig, "cpu", torch.float64)
    t = lambda a: torch.as_tensor(np.asarray(a, np.float64))  # noqa: E731
    m = render_lumitexels(rt, t(positions), t(fit.normal), t(fit.tangent), t(fit.rho_d[:, 0]),
                          t(fit.rho_s[:, 0]), t(fit.alpha_x), t(fit.alpha_y))
    return (m @ patterns.to(torch.float64).t()).numpy()  # (n, k)


@pytest.fixture(scope="module")
def setting(mini_rig):
    rng = np.random.default_rng(7)
    patterns = torch.as_tensor(rng.integers(0, 256, (16, mini_rig.num_leds)) / 255.0, dtype=torch.float32)
    positions = np.zeros((REPLICATES, 3))
    truth = _truth(REPLICATES)
    clean = _measure(mini_rig, truth, patterns, positions)
    sigma = NOISE * np.linalg.norm(clean, axis=1, keepdims=True) / np.sqrt(clean.shape[1])
    noisy = clean + rng.normal(size=clean.shape) * sigma
    return patterns, positions, truth, np.repeat(noisy[:, None, :], 3, axis=1).astype(np.float32)


def test_predicted_std_matches_the_scatter_of_noisy_fits(mini_rig, setting):
    from pipeline.fit.confidence import parameter_uncertainty
    from pipeline.fit.refine import refine_with_measurements

    patterns, positions, truth, noisy = setting
    # the scatter of the anisotropic model's own fits (the isotropy test would swap some of
    # these 2:1 lobes for isotropic ones, which is not the spread the linearisation predicts)
    fit = refine_with_measurements(mini_rig, truth, noisy, patterns, positions, noise=0.0,
                                   isotropic_test=False)
    angle = np.degrees(np.arccos(np.clip(np.sum(fit.normal * truth.normal, -1), -1, 1)))
    actual_normal = float(np.sqrt(np.mean(angle**2)))
    actual_log_ax = float(np.sqrt(np.mean(np.log(fit.alpha_x / truth.alpha_x) ** 2)))
    pred = parameter_uncertainty(mini_rig, fit, noisy, positions, patterns, noise=NOISE)
    assert 0.6 < actual_normal / float(np.median(pred["normal_std_deg"])) < 1.6
    assert 0.6 < actual_log_ax / float(np.median(pred["log_alpha_x_std"])) < 1.6
    # twice the noise level, twice the predicted spread (the residual is below it here)
    twice = parameter_uncertainty(mini_rig, fit, noisy, positions, patterns, noise=2 * NOISE)
    doubled = 2 * np.median(pred["normal_std_deg"])
    assert np.median(twice["normal_std_deg"]) == pytest.approx(doubled, rel=0.05)


def test_an_unconstrained_roughness_is_capped_and_unfitted_points_too(mini_rig, setting):
    from pipeline.fit.confidence import ANGLE_CAP_DEG, LOG_ALPHA_CAP, parameter_uncertainty
    from pipeline.fit.flags import FitFlags

    patterns, positions, truth, _ = setting
    diffuse = truth.take(np.arange(4))
    diffuse.rho_s[:] = 0.0  # no specular lobe: nothing in the photographs says how rough it is
    diffuse.flags[3] = int(FitFlags.DARK)
    y = _measure(mini_rig, diffuse, patterns, positions[:4])
    pred = parameter_uncertainty(mini_rig, diffuse, np.repeat(y[:, None], 3, 1), positions[:4], patterns)
    assert np.all(pred["log_alpha_x_std"][:3] >= 1.0)
    assert pred["normal_std_deg"][3] == ANGLE_CAP_DEG and pred["log_alpha_x_std"][3] == LOG_ALPHA_CAP
    # the diffuse shading alone still says something of the normal (dense patterns, so not much)
    assert np.all(pred["normal_std_deg"][:3] < 30.0)


def test_compiled_and_torch_jacobians_agree(mini_rig, setting, monkeypatch):
    from pipeline.fit.confidence import parameter_uncertainty

    patterns, positions, truth, noisy = setting
    fit = truth.take(np.arange(8))
    compiled = parameter_uncertainty(mini_rig, fit, noisy[:8], positions[:8], patterns)
    monkeypatch.setenv("LUMISTAGE_FIT_KERNELS", "0")  # the torch model's Jacobian instead
    plain = parameter_uncertainty(mini_rig, fit, noisy[:8], positions[:8], patterns)
    for key, values in compiled.items():
        np.testing.assert_allclose(values, plain[key], rtol=2e-3, err_msg=key)
