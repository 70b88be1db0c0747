"""Parameter errors of a fit against known truth, honouring the model's symmetries.

(t, αx, αy), (n × t, αy, αx) and (-t, αx, αy) describe the same lobe, so both sides are
put in canonical form (αx >= αy) before comparing; the tangent is compared modulo π and
only where the true lobe is clearly anisotropic (αx / αy >= 1.5).
"""

from __future__ import annotations

import numpy as np

ANISOTROPIC_RATIO = 1.5


def canonical(normal: np.ndarray, tangent: np.ndarray, alpha_x: np.ndarray, alpha_y: np.ndarray
              ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(tangent, αx, αy) with αx >= αy: swapping the alphas turns the tangent into n × t."""
    swap = alpha_y > alpha_x
    b = np.cross(normal, tangent)
    t = np.where(swap[:, None], b, tangent)
    return t, np.maximum(alpha_x, alpha_y), np.minimum(alpha_x, alpha_y)


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.maximum(np.linalg.norm(v, axis=-1, keepdims=True), 1e-30)


def parameter_errors(truth: dict[str, np.ndarray], fit: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """Per-point errors: normal_deg, tangent_deg (NaN where isotropic), alpha_rel (max of the
    two), rho_d_abs and rho_s_abs (grey: channel mean), from dicts of (N, ...) arrays."""
    n_t, n_f = _unit(np.asarray(truth["normal"], np.float64)), _unit(np.asarray(fit["normal"], np.float64))
    t_t, ax_t, ay_t = canonical(n_t, _unit(np.asarray(truth["tangent"], np.float64)),
                                np.asarray(truth["alpha_x"], np.float64),
                                np.asarray(truth["alpha_y"], np.float64))
    t_f, ax_f, ay_f = canonical(n_f, _unit(np.asarray(fit["tangent"], np.float64)),
                                np.asarray(fit["alpha_x"], np.float64),
                                np.asarray(fit["alpha_y"], np.float64))
    normal_deg = np.degrees(np.arccos(np.clip(np.sum(n_t * n_f, axis=-1), -1.0, 1.0)))
    tangent_deg = np.degrees(np.arccos(np.clip(np.abs(np.sum(t_t * t_f, axis=-1)), 0.0, 1.0)))
    tangent_deg = np.where(ax_t / ay_t >= ANISOTROPIC_RATIO, tangent_deg, np.nan)
    alpha_rel = np.maximum(np.abs(ax_f - ax_t) / ax_t, np.abs(ay_f - ay_t) / ay_t)

    def grey(x: np.ndarray) -> np.ndarray:
        x = np.asarray(x, np.float64)
        return x.mean(axis=-1) if x.ndim == 2 else x

    return {
        "normal_deg": normal_deg,
        "tangent_deg": tangent_deg,
        "alpha_rel": alpha_rel,
        "rho_d_abs": np.abs(grey(fit["rho_d"]) - grey(truth["rho_d"])),
        "rho_s_abs": np.abs(grey(fit["rho_s"]) - grey(truth["rho_s"])),
    }


def summary(errors: dict[str, np.ndarray], rho_s_truth: np.ndarray, visible: np.ndarray
            ) -> dict[str, float]:
    """The medians the accuracy targets are stated in (alphas where ρs >= 0.1).

    ``visible``: points whose lumitexel is not all zero (a normal facing away from the
    camera leaves nothing to fit); medians are over those.
    """
    spec = visible & (np.asarray(rho_s_truth) >= 0.1)
    tan = errors["tangent_deg"][spec]
    tan = tan[np.isfinite(tan)]
    return {
        "median_normal_deg": float(np.median(errors["normal_deg"][visible])),
        "median_alpha_rel": float(np.median(errors["alpha_rel"][spec])),
        "median_tangent_deg": float(np.median(tan)) if tan.size else float("nan"),
        "median_rho_d_abs": float(np.median(errors["rho_d_abs"][visible])),
        "median_rho_s_abs": float(np.median(errors["rho_s_abs"][visible])),
        "p90_normal_deg": float(np.quantile(errors["normal_deg"][visible], 0.9)),
        "p90_alpha_rel": float(np.quantile(errors["alpha_rel"][spec], 0.9)),
    }
