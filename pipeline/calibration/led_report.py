"""Per-LED figures of an LED geometry calibration, and the Ψ curves it fitted, for people to read.

``led_virtual.figures`` gives the medians against a true rig; this module gives one row per LED
(what a real rig can show: triangulation residual, how far the LED moved and tilted from its
nominal values, Ψ's exponent over the cosines the patch saw; and against the true rig when
there is one) and Ψ(cos θ) sampled for plotting. The studio's Calibrate step shows both.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pipeline.calibration.led_capture import LedCalibration
from pipeline.calibration.led_geometry import profile_error
from pipeline.physics.rig import Profile, Rig


@dataclass(frozen=True)
class LedRow:
    led: int
    board: str
    poses_seen: int
    line_rms_mm: float | None  # None: not triangulated
    moved_mm: float  # calibrated position against the nominal one
    tilt_deg: float  # calibrated normal against the nominal one
    exponent: float | None  # Ψ = cos^k; None: kept nominal
    cos_range: tuple[float, float] | None
    power_ratio: float | None  # calibrated grey power / nominal
    kept_nominal: str  # why the LED kept its nominal values ("" when calibrated)
    position_error_mm: float | None = None  # against the true rig (virtual rig only)
    normal_error_deg: float | None = None
    profile_error_rel: float | None = None


def _angle_deg(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.degrees(np.arccos(np.clip(a @ b / (np.linalg.norm(a) * np.linalg.norm(b)), -1, 1))))


def _profiles(rig: Rig) -> list[Profile]:
    return [p for b in rig.boards for p in b.profiles()]


def led_rows(nominal: Rig, cal: LedCalibration, true_rig: Rig | None = None) -> list[LedRow]:
    """One row per LED asked for, in the order calibrated."""
    names = [b.name for b in nominal.boards]
    true_profiles = _profiles(true_rig) if true_rig is not None else None
    rows = []
    for k in (int(v) for v in cal.leds):
        fit = cal.fits.get(k)
        err_pos = err_n = err_psi = None
        if true_rig is not None and fit is not None:
            err_pos = float(np.linalg.norm(cal.positions[k] - true_rig.positions[k]))
            err_n = _angle_deg(cal.normals[k], true_rig.normals[k])
            tp = true_profiles[k] if true_profiles is not None else None
            if tp is not None and tp.kind in ("uniform", "cosine_power"):
                err_psi = profile_error(tp.exponent if tp.kind == "cosine_power" else 0.0, fit.exponent,
                                        fit.cos_range)
        rows.append(LedRow(
            led=k, board=names[int(nominal.board_index[k])], poses_seen=cal.poses_seen.get(k, 0),
            line_rms_mm=cal.line_rms_mm.get(k),
            moved_mm=float(np.linalg.norm(cal.positions[k] - nominal.positions[k])),
            tilt_deg=_angle_deg(cal.normals[k], nominal.normals[k]),
            exponent=None if fit is None else float(fit.exponent),
            cos_range=None if fit is None else (float(fit.cos_range[0]), float(fit.cos_range[1])),
            power_ratio=None if fit is None else float(cal.power_rgb[k].mean() / nominal.power_rgb[k].mean()),
            kept_nominal=cal.unresolved.get(k, "" if fit is not None else "not fitted"),
            position_error_mm=err_pos, normal_error_deg=err_n, profile_error_rel=err_psi))
    return rows


@dataclass(frozen=True)
class PsiCurve:
    led: int
    cos_theta: np.ndarray  # (n,) over the cosines the patch saw
    fitted: np.ndarray  # (n,) Ψ the calibration fitted
    nominal: np.ndarray  # (n,) Ψ of the nominal rig file
    true: np.ndarray | None  # (n,) Ψ of the true rig (virtual rig only)


def plotted_leds(cal: LedCalibration, count: int = 5) -> list[int]:
    """``count`` calibrated LEDs spread over the fitted Ψ exponents (the flattest, the steepest and
    between), so the plotted curves show the range the rig has rather than near-copies."""
    done = sorted((int(k) for k in cal.leds if int(k) in cal.fits), key=lambda k: cal.fits[k].exponent)
    if len(done) <= count:
        return done
    picks = np.linspace(0, len(done) - 1, count).round().astype(int)
    return [done[i] for i in dict.fromkeys(picks.tolist())]


def psi_curves(nominal: Rig, cal: LedCalibration, leds: list[int], true_rig: Rig | None = None,
               samples: int = 48) -> list[PsiCurve]:
    """Ψ(cos θ) of ``leds`` as fitted, nominal and true, over the cosines the patch saw for each."""
    nom_p = _profiles(nominal)
    true_p = _profiles(true_rig) if true_rig is not None else None
    out = []
    for k in leds:
        fit = cal.fits[k]
        c = np.linspace(fit.cos_range[0], fit.cos_range[1], samples)
        out.append(PsiCurve(k, c, np.clip(c, 0, 1) ** fit.exponent, nom_p[k].evaluate(c),
                            None if true_p is None else true_p[k].evaluate(c)))
    return out
