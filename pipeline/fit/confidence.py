"""Per-point parameter uncertainty from the fit's Jacobian at the measurements' noise level.

At the solution p of a least-squares fit of measurements y (k values) with Jacobian J
(k x 7: the frame's rotations ω_t, ω_b, ω_n, ln αx, ln αy, ρd, ρs), the linearised
covariance of the parameters is ``C = σ² (JᵀJ)⁻¹`` for measurement noise of standard
deviation σ (Gauss–Markov; the Cramér–Rao bound for Gaussian noise). σ² is the larger of

- the noise level the reconstruction assumes, ``(noise ‖y‖)² / k`` (the refinement's
  stop level: relative noise ``noise`` of the measurements, docs/reconstruction.md), and
- the residual's own estimate, ``‖r‖² / (k − 7)``,

so a fit that does not reach the noise level is not credited with it. Reported per point:
the normal's angular standard deviation ``sqrt(C_tt + C_bb)`` (a rotation about t or b tilts
n; the RMS angle of a small isotropic tilt), the tangent's about the normal ``sqrt(C_nn)``,
and the standard deviations of ln αx and ln αy, capped where the measurements do not
constrain a parameter at all (a texel with no specular lobe has no roughness). The
Jacobian is the fitter's analytic one, seen through the patterns for a patterns session,
evaluated once at the solution: on the CPU by the compiled LM's own normal equations
(``confidence_kernel.jtj_points``: one LM iteration's work per point), elsewhere by the torch model
(pipeline.fit.model.evaluate); the 7 x 7 inverse is in float64.
"""

from __future__ import annotations

import math

import numpy as np
import torch

from pipeline.fit import kernels
from pipeline.fit.fitter import FitResult
from pipeline.fit.flags import FitFlags
from pipeline.fit.model import NUM_PARAMS, PointGeometry, evaluate, point_geometry
from pipeline.fit.problem import project, solve_albedo
from pipeline.fit.start import frame_from
from pipeline.physics.lumitexel import RigTensors
from pipeline.physics.rig import Rig

FIELDS = ("normal_std_deg", "tangent_std_deg", "log_alpha_x_std", "log_alpha_y_std")
ANGLE_CAP_DEG = 90.0  # an angle no better known than this is not known at all
LOG_ALPHA_CAP = 5.0  # ln α spans ln 0.005 .. ln 0.6 = 4.8 in the fitter's box
CHUNK_ELEMENTS = 1 << 20  # points x LEDs per Jacobian evaluation (~60 bytes each)
_UNFITTED = int(FitFlags.DARK | FitFlags.FEW_SAMPLES | FitFlags.INVALID_INPUT)


def parameter_uncertainty(rig: Rig, fit: FitResult, measurements: torch.Tensor | np.ndarray,
                          positions: torch.Tensor | np.ndarray, projection: torch.Tensor | None = None,
                          noise: float = 0.01, device: str = "cpu", geometry: PointGeometry | None = None
                          ) -> dict[str, np.ndarray]:
    """Standard deviations (N,) of each point's parameters, keyed by FIELDS.

    ``measurements`` (N, 3, k): what was fitted, per RGB channel (the grey mean is used, as
    the fit uses it); with ``projection`` (k, c) they are photograph values ``W m``, without
    it lumitexels (k = c). ``geometry``: ``point_geometry`` of ``positions`` (float32, on
    ``device``) when the caller has it already.
    """
    dt = torch.float32
    y_rgb = torch.as_tensor(measurements, dtype=dt, device=device)
    y = y_rgb.mean(dim=1)
    pos = torch.as_tensor(positions, dtype=dt, device=device)
    proj = None if projection is None else projection.to(device=device, dtype=dt)
    n = y.shape[0]
    rig_t = RigTensors.from_rig(rig, device, dt)
    out = {name: np.empty(n, np.float32) for name in FIELDS}
    step = max(1, CHUNK_ELEMENTS // max(1, rig.num_leds))
    compiled = torch.device(device).type == "cpu" and kernels.available()
    with torch.no_grad():
        for s in range(0, n, step):
            sl = slice(s, min(n, s + step))
            gauss_newton = _compiled_jtj if compiled else _torch_jtj
            geo = point_geometry(rig_t, pos[sl]) if geometry is None else geometry.part(sl)
            jtj, cost = gauss_newton(geo, fit, sl, y[sl], proj, device)
            cov = _covariance(jtj, cost, y[sl], noise)
            normal = torch.sqrt(torch.clamp(cov[:, 0, 0] + cov[:, 1, 1], min=0.0))
            values = (torch.rad2deg(normal), torch.rad2deg(torch.sqrt(torch.clamp(cov[:, 2, 2], min=0.0))),
                      torch.sqrt(torch.clamp(cov[:, 3, 3], min=0.0)),
                      torch.sqrt(torch.clamp(cov[:, 4, 4], min=0.0)))
            caps = (ANGLE_CAP_DEG, ANGLE_CAP_DEG, LOG_ALPHA_CAP, LOG_ALPHA_CAP)
            for name, v, cap in zip(FIELDS, values, caps, strict=True):
                v = torch.nan_to_num(v, nan=cap, posinf=cap).clamp(max=cap)
                out[name][sl] = v.cpu().numpy()
    unfitted = (fit.flags & _UNFITTED) != 0
    for name, cap in zip(FIELDS, (ANGLE_CAP_DEG, ANGLE_CAP_DEG, LOG_ALPHA_CAP, LOG_ALPHA_CAP), strict=True):
        out[name][unfitted] = cap
    return out


def _frames(fit: FitResult, sl: slice, device: str, dtype: torch.dtype
            ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    frame = frame_from(torch.as_tensor(fit.normal[sl], device=device, dtype=dtype),
                       torch.as_tensor(fit.tangent[sl], device=device, dtype=dtype))
    ax = torch.as_tensor(fit.alpha_x[sl], device=device, dtype=dtype)
    ay = torch.as_tensor(fit.alpha_y[sl], device=device, dtype=dtype)
    return frame, ax, ay


def _torch_jtj(geo: PointGeometry, fit: FitResult, sl: slice, y: torch.Tensor,
               proj: torch.Tensor | None, device: str) -> tuple[torch.Tensor, torch.Tensor]:
    """JᵀJ (n, 7, 7) float64 and the cost (n,) of the points ``sl`` of ``fit``, by the torch model."""
    frame, ax, ay = _frames(fit, sl, device, y.dtype)
    rd, rs, cost = solve_albedo(project(evaluate(geo, frame, ax, ay), proj), y)  # grey, as LM fits
    jac = project(evaluate(geo, frame, ax, ay, rd, rs), proj).jac
    assert jac is not None
    j = jac.to(torch.float64)
    return torch.bmm(j, j.transpose(1, 2)), cost.to(torch.float64)


def _compiled_jtj(geo: PointGeometry, fit: FitResult, sl: slice, y: torch.Tensor,
                  proj: torch.Tensor | None, device: str) -> tuple[torch.Tensor, torch.Tensor]:
    """The same by the compiled LM's normal equations (confidence_kernel.jtj_points), threaded."""
    from pipeline.fit.confidence_kernel import jtj_points
    from pipeline.fit.engines.compiled import projection_for_kernels

    arrays = geo.kernel_arrays()
    frame, ax, ay = _frames(fit, sl, "cpu", torch.float64)
    frames = frame.contiguous().numpy()
    alphas = torch.stack([ax, ay], dim=1).contiguous().numpy()
    yn = y.contiguous().numpy()
    pt = projection_for_kernels(proj)
    n = len(geo)
    idx = np.arange(n, dtype=np.int64)
    jtj = np.zeros((n, NUM_PARAMS, NUM_PARAMS))
    cost = np.zeros(n)

    def run(part: slice) -> None:
        jtj_points(idx[part], *arrays, yn, pt, frames[part], alphas[part], jtj[part], cost[part])

    kernels.parallel_points(run, n, torch.get_num_threads())
    return torch.from_numpy(jtj), torch.from_numpy(cost)


def measurement_variance(cost: torch.Tensor, y: torch.Tensor, noise: float) -> torch.Tensor:
    """σ² per measurement of each point (n,): the larger of the noise level's, (noise ‖y‖)² / k,
    and the residual's own estimate, cost / (k − 7), so a point that does not fit down to the
    noise level is not credited with it (also the refinement's isotropy test's variance)."""
    k = y.shape[1]
    yy = torch.sum(y * y, dim=-1)
    return torch.maximum(noise * noise * yy / k, cost / max(k - NUM_PARAMS, 1))


def _covariance(jtj: torch.Tensor, cost: torch.Tensor, y: torch.Tensor, noise: float) -> torch.Tensor:
    """σ² (JᵀJ)⁻¹ (n, 7, 7) float64, σ² as the module says."""
    jtj = jtj.to(torch.float64).cpu()
    sigma2 = measurement_variance(cost.to(torch.float64).cpu(), y.to(torch.float64).cpu(), noise)
    # a tiny ridge keeps an unconstrained direction finite (then capped) instead of singular
    ridge = 1e-12 * torch.clamp(torch.diagonal(jtj, dim1=1, dim2=2).mean(-1), min=1e-300)
    eye = torch.eye(NUM_PARAMS, dtype=torch.float64, device=jtj.device)
    inv = torch.linalg.inv(jtj + ridge.view(-1, 1, 1) * eye)
    return sigma2.view(-1, 1, 1) * inv


def summary(values: dict[str, np.ndarray], mask: np.ndarray | None = None) -> dict[str, float]:
    """Medians of each field over ``mask`` (for reports)."""
    out = {}
    for name, v in values.items():
        sel = v if mask is None else v[mask]
        out[f"{name}_median"] = float(np.median(sel)) if sel.size else math.nan
    return out
