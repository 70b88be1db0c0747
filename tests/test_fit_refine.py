"""Refinement of a fit against linear measurements (pipeline.fit.refine) and the projected LM."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from pipeline.fit import FitFlags, fit_lumitexels
from pipeline.fit.refine import refine_with_measurements
from pipeline.fit.synthetic import synthetic_set
from pipeline.ldae.modelio import load_model


def _angle_deg(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.degrees(np.arccos(np.clip(np.sum(a * b, axis=-1), -1.0, 1.0)))


@pytest.fixture(scope="module")
def problem(mini_rig):
    """Points of Sec. 5.2, their measurements under mini-16's uint8 patterns, and a perturbed fit."""
    data = synthetic_set(mini_rig, 96, seed=11)
    keep = data.visible
    lum, pos = data.lumitexels[keep], data.positions[keep]
    truth = {k: v[keep] for k, v in data.truth.items()}
    patterns = load_model("mini-16", mini_rig).patterns_quantized().cpu()
    meas = (torch.as_tensor(lum) @ patterns.t()).unsqueeze(1).expand(-1, 3, -1).numpy().copy()
    exact = fit_lumitexels(mini_rig, lum, pos)
    # a start as a decoder leaves it: normal tilted by ~3 degrees, roughness 30 % off, albedo off
    start = exact.take(np.arange(len(exact)))
    gen = np.random.default_rng(0)
    start.normal = start.normal + gen.normal(0.0, 0.05, start.normal.shape).astype(np.float32)
    start.normal[:, 2] = np.abs(start.normal[:, 2])
    start.normal /= np.linalg.norm(start.normal, axis=-1, keepdims=True)
    start.tangent -= np.sum(start.tangent * start.normal, axis=-1, keepdims=True) * start.normal
    start.tangent /= np.linalg.norm(start.tangent, axis=-1, keepdims=True)
    start.alpha_x = np.minimum(start.alpha_x * 1.3, 0.55)
    start.alpha_y *= 0.75
    start.rho_s *= 0.5
    return truth, meas, pos, patterns, start


def _measurement_residual(rig, fit, meas, patterns, pos) -> np.ndarray:
    from pipeline.physics.lumitexel import RigTensors, render_lumitexels

    t = lambda v: torch.as_tensor(np.asarray(v, dtype=np.float64))  # noqa: E731
    m = render_lumitexels(RigTensors.from_rig(rig, dtype=torch.float64), t(pos), t(fit.normal),
                          t(fit.tangent), t(fit.rho_d.mean(axis=1)), t(fit.rho_s.mean(axis=1)),
                          t(fit.alpha_x), t(fit.alpha_y))
    b = m @ patterns.double().t()
    target = t(meas[:, 0])
    return (torch.linalg.vector_norm(b - target, dim=-1) / torch.linalg.vector_norm(target, dim=-1)).numpy()


def test_refinement_recovers_the_fit_from_its_measurements(mini_rig, problem) -> None:
    truth, meas, pos, patterns, start = problem
    refined = refine_with_measurements(mini_rig, start, meas, patterns, pos, noise=0.0)
    before = _measurement_residual(mini_rig, start, meas, patterns, pos)
    after = _measurement_residual(mini_rig, refined, meas, patterns, pos)
    assert np.median(before) > 0.03  # the perturbed start is visibly wrong in measurement space
    assert np.median(after) < 1e-3
    assert np.all(after <= before * 1.001 + 1e-6)  # LM only accepts improvements
    err_before = np.median(_angle_deg(start.normal, truth["normal"]))
    err_after = np.median(_angle_deg(refined.normal, truth["normal"]))
    assert err_after < 0.5 * err_before
    assert np.median(np.abs(refined.residual)) < 1e-3  # the reported residual is the measurements'
    for name, a in refined.arrays().items():
        assert np.all(np.isfinite(a)), name


def test_points_already_at_the_noise_level_do_not_move(mini_rig, problem) -> None:
    _, meas, pos, patterns, start = problem
    before = _measurement_residual(mini_rig, start, meas, patterns, pos)
    noise = float(np.median(before))
    refined = refine_with_measurements(mini_rig, start, meas, patterns, pos, noise=noise,
                                       isotropic_test=False)  # (the stop alone)
    still = before <= noise * 0.999
    assert still.sum() >= 10
    np.testing.assert_allclose(refined.alpha_x[still], start.alpha_x[still], rtol=1e-5)
    np.testing.assert_allclose(refined.normal[still], start.normal[still], atol=1e-5)
    after = _measurement_residual(mini_rig, refined, meas, patterns, pos)
    assert np.all(after[~still] <= before[~still] * 1.001 + 1e-6)
    assert np.median(after[~still]) < 0.5 * np.median(before[~still])


def test_skipped_points_keep_their_fit_and_flags(mini_rig, problem) -> None:
    _, meas, pos, patterns, start = problem
    fit = start.take(np.arange(8))
    fit.flags[:3] |= np.uint32(FitFlags.DARK)
    refined = refine_with_measurements(mini_rig, fit, meas[:8], patterns, pos[:8], noise=0.0)
    np.testing.assert_array_equal(refined.flags, fit.flags)
    np.testing.assert_array_equal(refined.normal[:3], fit.normal[:3])
    assert not np.array_equal(refined.normal[3:], fit.normal[3:])
    with pytest.raises(ValueError, match="measurements"):
        refine_with_measurements(mini_rig, fit, meas[:8, :, :5], patterns, pos[:8])
    with pytest.raises(ValueError, match="noise"):
        refine_with_measurements(mini_rig, fit, meas[:8], patterns, pos[:8], noise=1.5)


def test_noise_sweep_refuses_a_folder_that_is_not_a_finished_demo(tmp_path) -> None:
    from pipeline.errors import LumistageError
    from pipeline.experiments.refine_noise import sweep

    with pytest.raises(LumistageError, match="not a finished demo folder"):
        sweep([tmp_path], [0.01], tmp_path / "out")


def test_restarts_find_the_lobe_a_bad_start_misses_and_never_end_worse(mini_rig, problem) -> None:
    """A decoded fit with an anisotropic lobe across the true one (turned by 90°): LM from it
    alone stays in the wrong valley for some points; the grid restarts
    (pipeline.fit.refine.RESTART_ALPHAS) reach the truth's residual, and a point keeps whichever
    refinement ended lower (seen: 4 of the 8 stuck points restarted to 1e-7)."""
    _, meas, pos, patterns, start = problem
    bad = start.take(np.arange(len(start)))
    bad.tangent = np.cross(bad.normal, bad.tangent).astype(np.float32)  # the lobe turned by 90°
    bad.alpha_x = np.full_like(bad.alpha_x, 0.3)
    bad.alpha_y = np.full_like(bad.alpha_y, 0.01)
    plain = refine_with_measurements(mini_rig, bad, meas, patterns, pos, noise=0.0, restarts=False)
    again = refine_with_measurements(mini_rig, bad, meas, patterns, pos, noise=0.0)
    r_plain = _measurement_residual(mini_rig, plain, meas, patterns, pos)
    r_again = _measurement_residual(mini_rig, again, meas, patterns, pos)
    # (1e-5: noise-free residuals of 1e-7 .. 1e-6 are at float32's resolution, and the two
    # runs' first fits can part in their last bits, docs/distributed.md; this failed once at 1e-6)
    assert np.all(r_again <= r_plain * 1.001 + 1e-5)
    stuck = r_plain > 0.01
    assert stuck.sum() >= 3, "the bad start must leave some points in the wrong valley"
    solved = r_again[stuck] < 1e-4
    assert solved.sum() >= max(3, stuck.sum() // 2), (r_plain[stuck], r_again[stuck])


def test_an_isotropic_lobe_is_kept_isotropic_unless_the_photographs_say_otherwise(mini_rig) -> None:
    """Glossy points, half isotropic (α 0.1), half brushed (0.25 x 0.05), measured through
    mini-16's patterns with 1 % noise, from starts with a spurious stretch: the isotropy test
    (pipeline.fit.refine.ISOTROPIC_TEST_CHI2) makes most isotropic points isotropic, where the
    plain refinement leaves them stretched, and keeps the brushed points' anisotropy."""
    from pipeline.physics.lumitexel import RigTensors, render_lumitexels

    data = synthetic_set(mini_rig, 160, seed=21)
    keep = np.flatnonzero(data.visible)[:96]
    n = keep.size
    half = n // 2
    normal = data.truth["normal"][keep]
    tangent = data.truth["tangent"][keep]
    ax = np.where(np.arange(n) < half, 0.1, 0.25)
    ay = np.where(np.arange(n) < half, 0.1, 0.05)
    t = lambda v: torch.as_tensor(np.asarray(v, dtype=np.float64))  # noqa: E731
    lum = render_lumitexels(RigTensors.from_rig(mini_rig, dtype=torch.float64), t(data.positions[keep]),
                            t(normal), t(tangent), t(np.full(n, 0.3)), t(np.full(n, 0.5)), t(ax), t(ay))
    patterns = load_model("mini-16", mini_rig).patterns_quantized().cpu().double()
    gen = torch.Generator().manual_seed(22)
    clean = (lum @ patterns.t()).unsqueeze(1).expand(-1, 3, -1)
    meas = (clean * (1 + 0.01 * torch.randn(clean.shape, generator=gen, dtype=torch.float64))).float()
    start = fit_lumitexels(mini_rig, lum.float().numpy(), data.positions[keep])
    start.alpha_x = np.clip(ax * 1.4, 0.005, 0.6).astype(np.float32)  # a decoder's stretch
    start.alpha_y = np.clip(ay * 0.8, 0.005, 0.6).astype(np.float32)
    start.tangent = tangent.astype(np.float32)
    args = (mini_rig, start, meas.numpy(), patterns.float(), data.positions[keep])
    grey_noise = 0.01 / np.sqrt(3.0)  # 1 % per channel, averaged over three: the grey residual's level
    tested = refine_with_measurements(*args, restarts=False, noise=grey_noise)
    plain = refine_with_measurements(*args, restarts=False, isotropic_test=False, noise=grey_noise)
    stretch = lambda fit: np.abs(np.log(fit.alpha_x / fit.alpha_y))  # noqa: E731
    iso = np.arange(n) < half
    assert np.mean(stretch(tested)[iso] < 1e-6) >= 0.7
    assert np.mean(stretch(plain)[iso] < 1e-6) <= 0.1  # (equal only where it was chosen)
    # (seen: 1.0 and 0.0 of the isotropic points; 23 % of the brushed ones, which mini's 16
    # patterns at this noise fit isotropically within the test's margin, median ratio 3.95)
    assert np.mean(stretch(tested)[~iso] < 1e-6) <= 0.4
    assert np.median(stretch(tested)[~iso]) > np.log(3.0)  # the truth's ratio is 5
    # chosen isotropic only where it fits almost as well: never far worse in measurement space
    assert np.all(tested.residual <= plain.residual * 1.5 + 1e-4)
