"""Per-LED rows and Ψ curves of an LED geometry calibration (what the studio's Calibrate step shows)."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.calibration.led_capture import LedCalibration
from pipeline.calibration.led_geometry import OrientationFit, perturbed_rig
from pipeline.calibration.led_report import led_rows, plotted_leds, psi_curves
from pipeline.physics.rig import load_rig


def _calibration(rig, exponents: dict[int, float]) -> LedCalibration:
    cal = LedCalibration(np.array([*exponents, 7]), rig.positions.copy(), rig.normals.copy(),
                         rig.power_rgb.copy(), np.zeros(rig.num_leds))
    for k, e in exponents.items():
        cal.positions[k] += [0.0, 0.0, 1.5]
        cal.power_rgb[k] *= 1.1
        cal.exponents[k] = e
        cal.line_rms_mm[k], cal.poses_seen[k] = 0.01, 4
        cal.fits[k] = OrientationFit(cal.normals[k], cal.power_rgb[k], e, (0.5, 0.9), 0.003)
    cal.poses_seen[7] = 1
    cal.unresolved[7] = "an LED seen in 1 mirror pose(s) cannot be triangulated"
    return cal


def test_rows_say_what_moved_and_what_kept_its_nominal_values() -> None:
    rig = load_rig("mini")
    cal = _calibration(rig, {0: 1.0, 100: 0.3, 200: 2.0})
    rows = led_rows(rig, cal)  # a real rig: no true rig, no errors against it
    assert [r.led for r in rows] == [0, 100, 200, 7]
    r0 = rows[0]
    assert r0.board == rig.boards[0].name and r0.poses_seen == 4 and r0.line_rms_mm == 0.01
    assert r0.moved_mm == pytest.approx(1.5) and r0.tilt_deg == pytest.approx(0.0, abs=1e-6)
    assert r0.power_ratio == pytest.approx(1.1) and r0.exponent == 1.0 and r0.cos_range == (0.5, 0.9)
    assert r0.position_error_mm is None and r0.kept_nominal == ""
    kept = rows[-1]
    assert kept.exponent is None and kept.line_rms_mm is None and "1 mirror pose" in kept.kept_nominal
    # with the true rig: the errors of the values against it
    true = perturbed_rig(rig, 0)
    rows = led_rows(rig, cal, true)
    assert rows[0].position_error_mm == pytest.approx(np.linalg.norm(cal.positions[0] - true.positions[0]))
    assert rows[0].normal_error_deg > 1.0 and rows[0].profile_error_rel is not None
    assert rows[-1].position_error_mm is None  # not calibrated: nothing to score


def test_psi_curves_span_the_cosines_seen_and_plotted_leds_span_the_exponents() -> None:
    rig = load_rig("mini")
    cal = _calibration(rig, {k: e for k, e in zip(range(0, 80, 10), np.linspace(2.0, 0.3, 8), strict=True)})
    picks = plotted_leds(cal, 3)
    assert [cal.fits[k].exponent for k in picks] == pytest.approx([0.3, 0.3 + 1.7 * 4 / 7, 2.0])
    true = perturbed_rig(rig, 0)
    (curve,) = psi_curves(rig, cal, [picks[0]], true, samples=5)
    assert curve.cos_theta.tolist() == pytest.approx([0.5, 0.6, 0.7, 0.8, 0.9])
    assert curve.fitted == pytest.approx(curve.cos_theta ** 0.3)
    assert curve.nominal == pytest.approx(np.ones(5))  # mini's Ψ is uniform
    k_true = true.boards[0].profiles()[picks[0]].exponent
    assert curve.true == pytest.approx(curve.cos_theta ** k_true)
