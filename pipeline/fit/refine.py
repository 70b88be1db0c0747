"""Refinement in measurement space: fit the BRDF to the photographs, starting from the decoded fit.

The decoder turns # measurements into a c-entry lumitexel; its errors (a lobe a little off
or too wide, a highlight smeared over neighbouring LEDs) go straight into the fit. But the
encoder is known and linear: a BRDF's measurements are ``B = W m(p)`` exactly (W the
uint8 patterns as shown, m the renderer's lumitexel). So after fitting the decoded
lumitexel, the same Levenberg–Marquardt continues from that fit on the residual
``W m(p) - B`` of the measurements themselves (lm.levenberg_marquardt with a projection),
and the RGB albedos are solved by NNLS in measurement space. The decoded fit supplies
what # measurements cannot pin down alone (which of the many lobes with the same
measurements); the refinement makes the result agree with what the camera saw. LM only
accepts steps that lower the cost, so a point never ends worse in measurement space than
its start, and it stops at the measurements' noise level. This goes beyond Kang et al.
2018, which fits the decoded lumitexel only.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import replace

import numpy as np
import torch

from pipeline.fit.confidence import measurement_variance
from pipeline.fit.engines import FitEngine, select_engine
from pipeline.fit.fitter import FitResult, canonical, check_positions
from pipeline.fit.flags import FitFlags
from pipeline.fit.lm import LmSettings, LmState, initial_state, levenberg_marquardt
from pipeline.fit.model import PointGeometry, point_geometry
from pipeline.fit.start import frame_from, keep_lower_cost
from pipeline.physics.lumitexel import RigTensors
from pipeline.physics.rig import Rig

# Stop at the noise level instead of fitting the noise (the discrepancy principle): with
# 16 measurements a point that keeps going trades a fit to the noise for spurious lobes.
# 1 % is the virtual camera's relative shot noise at full scale; docs/reconstruction.md
# has the sweep behind it.
DEFAULT_NOISE = 0.01
# Restarts of the points the refinement leaves well above the noise level: the best of a grid of
# roughness pairs (αx along the tangent) and tangent directions about the refined normal, by
# their cost against the measurements, refined in turn; the lower final cost is kept. The
# decoded fit can leave a point in a valley of the wrong lobe width or direction, which the
# # measurements alone tell apart (docs/reconstruction.md, "Restarts").
RESTART_ALPHAS = ((0.03, 0.03), (0.08, 0.03), (0.08, 0.08), (0.2, 0.03), (0.2, 0.08), (0.2, 0.2))
RESTART_TANGENT_DEG = (0.0, 45.0, 90.0, 135.0)
# Only points the refinement left clearly above the noise level are restarted: on the kang2018
# demo's sessions the points at 1-2x the noise took restarts that lowered their residual by
# 0.01-2 % (noise-level choices between lobes the photographs do not tell apart: leather lost
# 0.55 dB), while the misfits a restart repairs sat at ~10 % and fell by 80-90 %.
RESTART_ABOVE_NOISE = 2.0
# Model selection: an isotropic lobe (αx = αy, no tangent: 2 parameters fewer) replaces the
# anisotropic fit unless the anisotropic one lowers the cost by more than this many noise
# variances — the likelihood-ratio test with 2 degrees of freedom at 5 % (χ²₂, 0.95). At the
# demo's noise the 32 photographs of an isotropic glossy paint are fitted a little better by a
# spuriously stretched lobe, which then misplaces the highlight under a grazing light
# (docs/reconstruction.md, "Isotropic unless the photographs say otherwise").
ISOTROPIC_TEST_CHI2 = 5.991
# An isotropic start (the geometric mean roughness, the anisotropic fit's frame) this many noise
# variances above the anisotropic cost is not refined: LM never brought one within the test (on
# the kang2018 demos the chosen points started at most 135 variances above, the brushed disc's at
# 1,039 and more), and those points made the test cost 1.4x the refinement's time on brushed metal.
ISOTROPIC_SCREEN = 1000.0
RESTART_MIN_COS_VIEW = 0.1  # a restart's view at most 84° from its normal (or the first fit's)
_SKIP = int(FitFlags.DARK | FitFlags.FEW_SAMPLES | FitFlags.INVALID_INPUT)


def refine_with_measurements(
    rig: Rig,
    fit: FitResult,
    measurements: np.ndarray | torch.Tensor,
    patterns: torch.Tensor,
    positions: np.ndarray | torch.Tensor,
    device: str = "cpu",
    noise: float = DEFAULT_NOISE,
    settings: LmSettings | None = None,
    cancel: Callable[[], bool] | None = None,
    weights: np.ndarray | None = None,
    geometry: PointGeometry | None = None,
    restarts: bool = True,
    isotropic_test: bool = True,
) -> FitResult:
    """``fit`` (N points) refined against ``measurements`` (N, 3, k) = patterns (k, c) @ lumitexel.

    ``weights`` (N, k): how much each measurement counts (0 leaves it out: saturated; 1 in
    full). Points sharing a weight vector are refined together through the weighted rows
    of the patterns, so the compiled and the torch engines both take them unchanged.

    ``noise``: the relative noise of the measurements; a point stops once its relative
    grey residual is at or below it (docs/reconstruction.md). Points flagged DARK,
    FEW_SAMPLES or INVALID_INPUT keep their fit. ``residual`` of the result is the relative
    RGB residual of the measurements. ``geometry``: ``point_geometry`` of ``positions``
    (float32, on ``device``) when the caller has it already. ``restarts``: points left above
    twice the noise level are refined again from a grid of starts (RESTART_ALPHAS x
    RESTART_TANGENT_DEG) and keep the better of the two. ``isotropic_test``: each point is
    also fitted with an isotropic lobe, which it keeps unless the anisotropic fit is
    significantly better (ISOTROPIC_TEST_CHI2).
    """
    if not 0.0 <= noise < 1.0:
        raise ValueError(f"noise must be in [0, 1), got {noise}")
    settings = replace(settings or LmSettings(), good_enough=noise)
    dt = torch.float32
    # torch.as_tensor takes numpy arrays and tensors on any device alike
    b = torch.as_tensor(measurements, dtype=dt, device=device)
    if b.ndim != 3 or b.shape[1] != 3 or b.shape[2] != patterns.shape[0]:
        raise ValueError(f"measurements: shape {tuple(b.shape)} must be (N, 3, {patterns.shape[0]})")
    pos = torch.as_tensor(positions, dtype=dt, device=device)
    check_positions(pos, len(fit), "the fit")
    if geometry is not None and len(geometry) != len(fit):
        raise ValueError(f"geometry: {len(geometry)} points, but the fit has {len(fit)}")
    proj = patterns.to(device=device, dtype=dt)
    idx = np.flatnonzero((fit.flags & _SKIP) == 0)
    out = fit.take(np.arange(len(fit)))
    if idx.size == 0:
        return out
    if weights is None:
        _refine_group(rig, fit, out, idx, b, proj, pos, device, settings, cancel, geometry, restarts,
                      isotropic_test)
        return out
    w = np.asarray(weights, np.float32)
    if w.shape != (len(fit), proj.shape[0]):
        raise ValueError(f"weights: shape {w.shape} must be ({len(fit)}, {proj.shape[0]})")
    groups, inverse = np.unique(w[idx], axis=0, return_inverse=True)
    for g, row in enumerate(groups):
        members = idx[inverse.reshape(-1) == g]
        keep = np.flatnonzero(row > 0)
        if keep.size < 2:  # nothing left to refine against: the decoded fit stands
            continue
        wk = torch.as_tensor(row[keep], dtype=dt, device=device)
        sel = torch.as_tensor(keep, device=device)
        _refine_group(rig, fit, out, members, b[:, :, sel] * wk, proj[sel] * wk[:, None], pos, device,
                      settings, cancel, geometry, restarts, isotropic_test)
    return out


def _refine_group(rig: Rig, fit: FitResult, out: FitResult, idx: np.ndarray, b: torch.Tensor,
                  proj: torch.Tensor, pos: torch.Tensor, device: str, settings: LmSettings,
                  cancel: Callable[[], bool] | None, geometry: PointGeometry | None = None,
                  restarts: bool = True, isotropic_test: bool = True) -> None:
    """Refine the points ``idx`` of ``fit`` against measurements ``b`` through ``proj``, into ``out``."""
    sel = torch.as_tensor(idx, device=device)
    dt = b.dtype
    if geometry is None:
        geo = point_geometry(RigTensors.from_rig(rig, device, dt), pos[sel])
    elif idx.size == len(geometry):  # every point (idx is sorted and unique): no copy
        geo = geometry
    else:
        geo = geometry.select(sel)
    frame = frame_from(torch.as_tensor(fit.normal[idx], device=device),
                       torch.as_tensor(fit.tangent[idx], device=device))
    ax = torch.as_tensor(fit.alpha_x[idx], device=device).clamp(settings.alpha_min, settings.alpha_max)
    ay = torch.as_tensor(fit.alpha_y[idx], device=device).clamp(settings.alpha_min, settings.alpha_max)
    rgb = b[sel].contiguous()
    grey = rgb.mean(dim=1)
    with torch.no_grad():
        engine = select_engine(device)
        state = initial_state(geo, grey, frame, ax, ay, proj, engine=engine)
        state = levenberg_marquardt(geo, grey, state, settings, cancel, proj, engine=engine)
        if restarts:
            state = _restart_above_noise(geo, grey, state, proj, settings, cancel, engine)
        if isotropic_test:
            state = _prefer_isotropic(geo, grey, state, proj, settings, cancel, engine)
        ax, ay = torch.exp(state.log_ax), torch.exp(state.log_ay)
        colour = engine.colour_fit(geo, rgb, state.frame, ax, ay, proj)
        rho_d, rho_s, residual = colour.rho_d, colour.rho_s, colour.residual
        normal, tangent, ax, ay = canonical(state.frame, ax, ay)
    out.normal[idx] = normal.cpu().numpy()
    out.tangent[idx] = tangent.cpu().numpy()
    out.alpha_x[idx] = ax.cpu().numpy()
    out.alpha_y[idx] = ay.cpu().numpy()
    out.rho_d[idx] = rho_d.cpu().numpy()
    out.rho_s[idx] = rho_s.cpu().numpy()
    out.residual[idx] = residual.cpu().numpy()
    out.iterations[idx] += state.iterations.cpu().numpy().astype(np.int32)


def _restart_above_noise(geo: PointGeometry, grey: torch.Tensor, state: LmState, proj: torch.Tensor,
                         settings: LmSettings, cancel: Callable[[], bool] | None, engine: FitEngine
                         ) -> LmState:
    """``state`` with each point above RESTART_ABOVE_NOISE x the noise level replaced by its
    refinement from the best grid start (RESTART_ALPHAS x RESTART_TANGENT_DEG about its
    normal) where that ends at a lower cost."""
    scale = torch.clamp(torch.sum(grey * grey, dim=-1), min=1e-30)
    above = torch.sqrt(state.cost / scale) > settings.good_enough * RESTART_ABOVE_NOISE
    todo = torch.nonzero(above).flatten()
    if todo.numel() == 0 or not RESTART_ALPHAS or not RESTART_TANGENT_DEG:  # an empty grid: none
        return state
    frame = state.frame[todo]  # the points are rows todo of geo and grey (no geometry copied)
    t, b, n = frame.unbind(1)
    best: LmState | None = None
    for degrees in RESTART_TANGENT_DEG:
        angle = math.radians(degrees)
        turned = frame_from(n, math.cos(angle) * t + math.sin(angle) * b)
        for ax, ay in RESTART_ALPHAS:
            alpha_x = torch.full((len(todo),), ax, dtype=grey.dtype, device=grey.device)
            alpha_y = torch.full_like(alpha_x, ay)
            start = initial_state(geo, grey, turned, alpha_x, alpha_y, proj, engine=engine, rows=todo)
            if best is None:
                best = start
            else:
                keep_lower_cost(best, start)
    assert best is not None
    again = levenberg_marquardt(geo, grey, best, settings, cancel, proj, engine=engine, rows=todo)
    # the model's 1 / cos θo lets a normal at right angles to the view fit anything with a tiny
    # ρs (the grid reached such points; in float32 the view then falls below the surface and
    # the colour fit is 0): a restart must see the view at least as squarely as the first fit
    view = geo.wo[todo].to(again.frame.dtype)
    cos_again = torch.sum(again.frame[:, 2] * view, dim=-1)
    cos_first = torch.sum(frame[:, 2] * view, dim=-1)
    better = (again.cost < state.cost[todo]) & (cos_again >= torch.clamp(cos_first, max=RESTART_MIN_COS_VIEW))
    keep = todo[better]
    for name in _STATE_FIELDS:
        getattr(state, name)[keep] = getattr(again, name)[better]
    state.iterations[todo] += again.iterations
    return state


def _prefer_isotropic(geo: PointGeometry, grey: torch.Tensor, state: LmState, proj: torch.Tensor,
                      settings: LmSettings, cancel: Callable[[], bool] | None, engine: FitEngine) -> LmState:
    """``state`` with each point replaced by its isotropic fit (started at the geometric mean
    roughness) unless the anisotropic one is significantly better: by more than
    ISOTROPIC_TEST_CHI2 noise variances, the variance per measurement being the larger of the
    noise level's (settings.good_enough, relative) and the anisotropic residual's own
    estimate (pipeline.fit.confidence.measurement_variance). Starts beyond ISOTROPIC_SCREEN are not
    refined."""
    alpha = torch.exp(0.5 * (state.log_ax + state.log_ay))
    start = initial_state(geo, grey, state.frame.clone(), alpha, alpha.clone(), proj, engine=engine)
    variance = measurement_variance(state.cost, grey, settings.good_enough)
    near = torch.nonzero(start.cost <= state.cost + ISOTROPIC_SCREEN * variance).flatten()
    if near.numel() == 0:
        return state
    iso = levenberg_marquardt(geo, grey, start.take(near), replace(settings, isotropic=True), cancel, proj,
                              engine=engine, rows=near)
    simpler = iso.cost <= state.cost[near] + ISOTROPIC_TEST_CHI2 * variance[near]
    chosen = near[simpler]
    for name in _STATE_FIELDS:
        getattr(state, name)[chosen] = getattr(iso, name)[simpler]
    state.iterations[near] += iso.iterations
    return state


# what a restart replaces of a point's state (its iterations are added instead)
_STATE_FIELDS = tuple(name for name in LmState.__dataclass_fields__ if name != "iterations")
