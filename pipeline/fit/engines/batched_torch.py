"""The batched torch engine: every point of a chunk steps together as tensors (any device).

Used where the compiled kernels are not (CUDA; numba missing or switched off with
``LUMISTAGE_FIT_KERNELS=0``). The damped normal equations (JᵀJ + λ diag JᵀJ) δ = -Jᵀr are
solved per point (7 x 7, batched). The frame moves by the rotation δω in its own axes,
ln α is clipped to its box and the albedos of every trial are re-solved exactly by
two-variable NNLS, so a step is accepted only when the true constrained cost falls. λ
adapts per point, and a point leaves the working set as soon as it has converged (early
stop): the remaining iterations touch only the points still moving.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import torch

from pipeline.errors import CancelledError
from pipeline.fit.engines.base import ColourFit
from pipeline.fit.model import NUM_PARAMS, PointGeometry, evaluate, rotate_frames
from pipeline.fit.problem import colour_albedo, lobe_s_min, project, solve_albedo
from pipeline.fit.state import LmSettings, LmState

# points x LEDs of the colour pass's torch temporaries at once (~200 MB in float32)
COLOUR_CHUNK_ELEMENTS = 1 << 20
# shrink the working set once this share of it is still active (copying costs ~4 model ops)
COMPACT_BELOW = 0.85


def tie_isotropic(a: torch.Tensor, g: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The damped systems ``a δ = -g`` (N, 7, 7) for isotropic lobes (lm_kernel.tie_isotropic):
    ln αy's row and column summed into ln αx's and held with the rotation about the normal;
    set δ[:, 4] = δ[:, 3] after the solve."""
    tie = torch.eye(NUM_PARAMS, dtype=a.dtype, device=a.device)
    tie[4, 3] = 1.0  # δ = P δ': ln αy takes ln αx's step
    tie[2, 2] = tie[4, 4] = 0.0
    held = torch.zeros_like(tie)
    held[2, 2] = held[4, 4] = 1.0
    return tie.T @ a @ tie + held, g @ tie


class PointProblems:
    """Targets ``y`` (N, c) (or measurements (N, k) with ``projection``) of points ``geo``,
    for the batched torch loop: a working set that :meth:`keep` narrows, and the torch
    model's trial costs and normal equations on it (tensors aligned with the working set).
    """

    def __init__(self, geo: PointGeometry, y: torch.Tensor, projection: torch.Tensor | None = None):
        self.geo, self.y, self.projection = geo, y, projection

    def keep(self, idx: torch.Tensor) -> None:
        """Narrow the working set to its entries ``idx``."""
        self.geo, self.y = self.geo.select(idx), self.y[idx]

    def trial(self, frame: torch.Tensor, alpha_x: torch.Tensor, alpha_y: torch.Tensor
              ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """ρd, ρs (exact NNLS) and the squared residual at the given frames and roughness."""
        return solve_albedo(project(evaluate(self.geo, frame, alpha_x, alpha_y), self.projection), self.y)

    def normal_equations(self, sub: torch.Tensor | None, frame: torch.Tensor, alpha_x: torch.Tensor,
                         alpha_y: torch.Tensor, rho_d: torch.Tensor, rho_s: torch.Tensor
                         ) -> tuple[torch.Tensor, torch.Tensor]:
        """JᵀJ (n, 7, 7) and Jᵀr (n, 7) for the working-set entries ``sub`` (None: all)."""
        geo = self.geo if sub is None else self.geo.select(sub)
        y = self.y if sub is None else self.y[sub]
        terms = project(evaluate(geo, frame, alpha_x, alpha_y, rho_d, rho_s), self.projection)
        assert terms.jac is not None
        jac = terms.jac
        r = rho_d.unsqueeze(-1) * terms.md + rho_s.unsqueeze(-1) * terms.ms - y
        return torch.bmm(jac, jac.transpose(1, 2)), torch.bmm(jac, r.unsqueeze(-1)).squeeze(-1)


class BatchedTorchEngine:
    """LM and trial costs through the torch model, all points of a chunk at once."""

    name = "batched-torch"
    # points x LEDs evaluated at once by the torch model: ~200 MB of temporaries
    chunk_elements = 1 << 20

    def colour_fit(self, geo: PointGeometry, rgb: torch.Tensor, frame: torch.Tensor, alpha_x: torch.Tensor,
                   alpha_y: torch.Tensor, projection: torch.Tensor | None = None) -> ColourFit:
        """The torch model's bases and per-channel NNLS, in slices of COLOUR_CHUNK_ELEMENTS points x LEDs."""
        n, c = len(geo), geo.led_factor.shape[1]
        step = max(16, COLOUR_CHUNK_ELEMENTS // max(1, c))
        parts = []
        for a in range(0, n, step):
            sl = slice(a, min(n, a + step))
            part = geo.part(sl)
            terms = project(evaluate(part, frame[sl], alpha_x[sl], alpha_y[sl]), projection)
            rd, rs, res = colour_albedo(terms, rgb[sl])
            s_min = None if projection is not None else lobe_s_min(part, frame[sl], alpha_x[sl], alpha_y[sl])
            parts.append((rd, rs, res, torch.linalg.vector_norm(terms.ms, dim=-1), s_min))
        if not parts:
            z = rgb.new_zeros((0, rgb.shape[1]))
            return ColourFit(z, z.clone(), rgb.new_zeros(0), rgb.new_zeros(0),
                             None if projection is not None else rgb.new_zeros(0))
        cols = list(zip(*parts, strict=True))
        s_min = None if projection is not None else torch.cat(cols[4])
        rd, rs, res, spec = (torch.cat(c) for c in cols[:4])
        return ColourFit(rd, rs, res, spec, s_min)

    def trial_costs(self, geo: PointGeometry, y: torch.Tensor, frame: torch.Tensor, alpha_x: torch.Tensor,
                    alpha_y: torch.Tensor, projection: torch.Tensor | None = None,
                    rows: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        if rows is not None:
            geo, y = geo.select(rows), y[rows]
        return solve_albedo(project(evaluate(geo, frame, alpha_x, alpha_y), projection), y)

    def levenberg_marquardt(self, geo: PointGeometry, y: torch.Tensor, state: LmState,
                            settings: LmSettings, cancel: Callable[[], bool] | None,
                            projection: torch.Tensor | None, exact: float,
                            rows: torch.Tensor | None = None) -> LmState:
        if rows is not None:  # this engine evaluates whole tensors: the subset as its own
            geo, y = geo.select(rows), y[rows]
        n = len(geo)
        dev, dt = y.device, y.dtype
        lo, hi = math.log(settings.alpha_min), math.log(settings.alpha_max)
        lam = torch.full((n,), settings.lambda_init, dtype=dt, device=dev)
        jtj = torch.zeros(n, NUM_PARAMS, NUM_PARAMS, dtype=dt, device=dev)
        g = torch.zeros(n, NUM_PARAMS, dtype=dt, device=dev)
        need_jac = torch.ones(n, dtype=torch.bool, device=dev)
        work = torch.arange(n, device=dev)  # points in the working set
        problems = PointProblems(geo, y, projection)
        eye = torch.eye(NUM_PARAMS, dtype=dt, device=dev)
        yy = torch.sum(y * y, dim=-1)
        state.converged |= state.cost <= exact * yy

        for _ in range(settings.max_iterations):
            if cancel is not None and cancel():
                raise CancelledError("fitting cancelled")
            active_w = ~state.converged[work]
            if not bool(active_w.any()):
                break
            if int(active_w.sum()) < COMPACT_BELOW * work.numel():
                keep = torch.nonzero(active_w).squeeze(-1)
                work = work[keep]
                problems.keep(keep)
                active_w = torch.ones(work.numel(), dtype=torch.bool, device=dev)
            ws = state.take(work)
            # Jacobians only where the point moved since the last one
            nj = need_jac[work] & active_w
            if bool(nj.any()):
                jidx = torch.nonzero(nj).squeeze(-1)
                sub = ws.take(jidx)
                jj, gg = problems.normal_equations(jidx if jidx.numel() < work.numel() else None, sub.frame,
                                                   torch.exp(sub.log_ax), torch.exp(sub.log_ay), sub.rho_d,
                                                   sub.rho_s)
                jtj[work[jidx]] = jj
                g[work[jidx]] = gg
                need_jac[work[jidx]] = False

            h = jtj[work]
            diag = torch.diagonal(h, dim1=1, dim2=2)
            floor = 1e-9 * torch.clamp(diag.mean(dim=1, keepdim=True), min=1e-30)
            damp = torch.clamp(diag, min=0) + floor
            a = h + (lam[work].unsqueeze(-1) * damp).unsqueeze(-1) * eye
            gw = g[work]
            if settings.isotropic:
                a, gw = tie_isotropic(a, gw)
            delta = -torch.linalg.solve(a + 1e-30 * eye, gw)
            if settings.isotropic:
                delta[:, 4] = delta[:, 3]
            # a roughness on its bound that the step pushes further out is held fixed and the
            # step re-solved without it (otherwise clipping spoils the step of the others)
            la = torch.stack([ws.log_ax, ws.log_ay], dim=-1)
            held = ((la <= lo + 1e-6) & (delta[:, 3:5] < 0)) | ((la >= hi - 1e-6) & (delta[:, 3:5] > 0))
            if bool(held.any()):
                free = torch.ones_like(delta, dtype=torch.bool)
                free[:, 3:5] = ~held
                mask = (free.unsqueeze(-1) & free.unsqueeze(-2)).to(dt)
                a_held = a * mask + eye * (~free).to(dt).unsqueeze(-1)
                delta = -torch.linalg.solve(a_held + 1e-30 * eye, gw * free.to(dt))
                if settings.isotropic:
                    delta[:, 4] = delta[:, 3]
            delta = torch.nan_to_num(delta, nan=0.0, posinf=0.0, neginf=0.0)

            omega = delta[:, :3]
            rot = torch.linalg.vector_norm(omega, dim=-1, keepdim=True)
            omega = omega * torch.clamp(settings.max_rotation / torch.clamp(rot, min=1e-30), max=1.0)
            step_a = torch.clamp(delta[:, 3:5], -settings.max_log_alpha_step, settings.max_log_alpha_step)
            frame_t = rotate_frames(ws.frame, omega)
            lax_t = torch.clamp(ws.log_ax + step_a[:, 0], lo, hi)
            lay_t = torch.clamp(ws.log_ay + step_a[:, 1], lo, hi)
            rd_t, rs_t, cost_t = problems.trial(frame_t, torch.exp(lax_t), torch.exp(lay_t))

            valid = (frame_t[:, 2, 2] >= settings.normal_z_min) & torch.isfinite(cost_t)
            accept = active_w & valid & (cost_t < ws.cost)
            reject = active_w & ~accept
            gain = ws.cost - cost_t
            moved = torch.maximum(rot.squeeze(-1), torch.maximum((lax_t - ws.log_ax).abs(),
                                                                  (lay_t - ws.log_ay).abs()))

            acc = work[accept]
            state.frame[acc] = frame_t[accept]
            state.log_ax[acc] = lax_t[accept]
            state.log_ay[acc] = lay_t[accept]
            state.rho_d[acc] = rd_t[accept]
            state.rho_s[acc] = rs_t[accept]
            state.cost[acc] = cost_t[accept]
            need_jac[acc] = True
            state.iterations[work[active_w]] += 1
            lam[acc] = torch.clamp(lam[acc] / 3.0, min=1e-7)
            rej = work[reject]
            lam[rej] = lam[rej] * 4.0

            small = (gain <= settings.ftol * ws.cost) | (moved <= settings.xtol)
            # a rejected step that is already below xtol means the point sits at its minimum
            # (noise floor): damping further would only shrink it (each try costs a model pass)
            stuck = (lam[work] > settings.lambda_max) | (moved <= settings.xtol)
            done = (accept & small) | (reject & stuck)
            done |= accept & (cost_t <= exact * yy[work])
            state.converged[work[done]] = True
        return state
