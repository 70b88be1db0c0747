"""Reference fitter: scipy.optimize.least_squares one point at a time (for the benchmark).

Same model (numpy transcription of pipeline.fit.model, checked against it in the tests),
same bounds (αx, αy in the fitter's box, ρd, ρs >= 0, normal in the upper hemisphere)
and the same start (pipeline.fit.fitter.first_start). The normal is parameterised by
spherical angles (θ, φ) with θ <= acos(normal_z_min), the tangent by its angle ψ in the
plane ⟂ n, from the same continuous basis the starts use. scipy's bounded solver is the
trust-region reflective method ('trf'); its Jacobian is by finite differences ('2-point').
"""

from __future__ import annotations

import math

import numpy as np


def _perp(n: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    a = 1.0 / (1.0 + n[2])
    b = -n[0] * n[1] * a
    return (np.array([1.0 - n[0] * n[0] * a, b, -n[0]]),
            np.array([b, 1.0 - n[1] * n[1] * a, -n[1]]))


class PointProblem:
    """One point's fixed geometry as numpy arrays: wi (c, 3), h (c, 3), wo (3,), factor, fresnel."""

    def __init__(self, wi: np.ndarray, h: np.ndarray, wo: np.ndarray, factor: np.ndarray,
                 fresnel: np.ndarray, target: np.ndarray) -> None:
        self.wi, self.h, self.wo = wi, h, wo
        self.factor, self.fresnel, self.target = factor, fresnel, target

    @staticmethod
    def frame(theta: float, phi: float, psi: float) -> np.ndarray:
        st = math.sin(theta)
        n = np.array([st * math.cos(phi), st * math.sin(phi), math.cos(theta)])
        u, v = _perp(n)
        t = math.cos(psi) * u + math.sin(psi) * v
        t = t - (t @ n) * n
        t /= np.linalg.norm(t)
        return np.stack([t, np.cross(n, t), n])

    def model(self, x: np.ndarray) -> np.ndarray:
        theta, phi, psi, lax, lay, rd, rs = x
        f = self.frame(theta, phi, psi)
        ax, ay = math.exp(lax), math.exp(lay)
        hl = self.h @ f.T
        wl = self.wi @ f.T
        wol = f @ self.wo
        if wol[2] <= 0:
            return np.zeros_like(self.target)
        wz = wl[:, 2]
        md = self.factor * np.maximum(wz, 0.0) / math.pi
        s = (hl[:, 0] / ax) ** 2 + (hl[:, 1] / ay) ** 2 + hl[:, 2] ** 2
        d = 1.0 / (math.pi * ax * ay * s * s)
        a2i = ((ax * wl[:, 0]) ** 2 + (ay * wl[:, 1]) ** 2) / np.maximum(wz * wz, 1e-12)
        a2o = ((ax * wol[0]) ** 2 + (ay * wol[1]) ** 2) / max(wol[2] ** 2, 1e-12)
        g = 2.0 / (1.0 + np.sqrt(1.0 + a2i)) * 2.0 / (1.0 + math.sqrt(1.0 + a2o))
        ms = self.factor * self.fresnel * d * g / (4.0 * wol[2])
        ms = np.where((wz > 0) & (hl[:, 2] > 0), ms, 0.0)
        return rd * md + rs * ms

    def residual(self, x: np.ndarray) -> np.ndarray:
        return self.model(x) - self.target


def start_vector(normal: np.ndarray, tangent: np.ndarray, ax: float, ay: float, rd: float, rs: float
                 ) -> np.ndarray:
    """The fitter's start as (θ, φ, ψ, ln αx, ln αy, ρd, ρs)."""
    theta = math.acos(min(1.0, max(-1.0, float(normal[2]))))
    phi = math.atan2(float(normal[1]), float(normal[0]))
    u, v = _perp(normal)
    psi = math.atan2(float(tangent @ v), float(tangent @ u))
    return np.array([theta, phi, psi, math.log(ax), math.log(ay), rd, rs])


def fit_point(problem: PointProblem, x0: np.ndarray, alpha_min: float, alpha_max: float,
              normal_z_min: float, max_nfev: int = 400) -> np.ndarray:
    from scipy.optimize import least_squares

    lo = np.array([0.0, -np.inf, -np.inf, math.log(alpha_min), math.log(alpha_min), 0.0, 0.0])
    hi = np.array([math.acos(normal_z_min), np.inf, np.inf, math.log(alpha_max), math.log(alpha_max),
                   np.inf, np.inf])
    x0 = np.clip(x0, lo + 1e-9 * (np.isfinite(lo)), hi - 1e-9 * (np.isfinite(hi)))
    res = least_squares(problem.residual, x0, bounds=(lo, hi), method="trf", max_nfev=max_nfev)
    return res.x


def as_fit(x: np.ndarray) -> dict[str, np.ndarray]:
    """Frame and parameters of a solution vector, in FitResult's (uncanonical) terms."""
    f = PointProblem.frame(x[0], x[1], x[2])
    return {"normal": f[2], "tangent": f[0], "alpha_x": math.exp(x[3]), "alpha_y": math.exp(x[4]),
            "rho_d": x[5], "rho_s": x[6]}

