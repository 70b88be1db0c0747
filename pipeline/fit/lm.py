"""Batched, box-constrained Levenberg–Marquardt over (frame, ln αx, ln αy, ρd, ρs).

Each point is its own 7-parameter problem; all points of a chunk step together as
tensors. The damped normal equations (JᵀJ + λ diag JᵀJ) δ = -Jᵀr are solved per point
(7 x 7, batched). The frame moves by the rotation δω in its own axes, ln α is clipped to
its box and the albedos of every trial are re-solved exactly by two-variable NNLS, so a
step is accepted only when the true constrained cost falls. λ adapts per point, and a
point leaves the working set as soon as it has converged (early stop): the remaining
iterations touch only the points still moving.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import torch

from pipeline.errors import CancelledError
from pipeline.fit import lm_kernel
from pipeline.fit.kernels import parallel_points
from pipeline.fit.model import NUM_PARAMS, PointGeometry, rotate_frames
from pipeline.fit.problem import PointProblems, projection_for_kernels, trial_costs, uses_kernels

# shrink the working set once this share of it is still active (copying costs ~4 model ops)
COMPACT_BELOW = 0.85
# points x LEDs per block of the compiled loop; cancel() is polled between blocks, which
# take at most ~0.3 s (40 iterations at ~15 ns per LED and iteration)
COMPILED_BLOCK_ELEMENTS = 1 << 19


@dataclass(frozen=True)
class LmSettings:
    alpha_min: float = 0.005
    alpha_max: float = 0.6
    normal_z_min: float = 0.02  # the normal stays in the upper hemisphere (θ <= 88.9°)
    max_iterations: int = 40
    ftol: float = 1e-5  # converged when an accepted step lowers the cost by less than this (relative)
    xtol: float = 1e-4  # ... or moves every parameter by less than this (rad, ln α)
    lambda_init: float = 1e-2
    lambda_max: float = 1e8
    max_rotation: float = 0.35  # rad per step
    max_log_alpha_step: float = 1.0
    # a point whose relative residual ||r|| / ||y|| is at or below this is done: with noisy
    # data, the discrepancy principle (stop at the noise level, do not fit the noise)
    good_enough: float = 0.0


@dataclass
class LmState:
    frame: torch.Tensor  # (N, 3, 3) rows t, b, n
    log_ax: torch.Tensor
    log_ay: torch.Tensor
    rho_d: torch.Tensor
    rho_s: torch.Tensor
    cost: torch.Tensor  # (N,) squared residual
    iterations: torch.Tensor  # (N,) int
    converged: torch.Tensor  # (N,) bool

    def take(self, idx: torch.Tensor) -> LmState:
        return LmState(*(getattr(self, f)[idx] for f in self.__dataclass_fields__))


def initial_state(geo: PointGeometry, y: torch.Tensor, frame: torch.Tensor, alpha_x: torch.Tensor,
                  alpha_y: torch.Tensor, projection: torch.Tensor | None = None) -> LmState:
    """The state at a given frame and roughness, with optimal albedos; see levenberg_marquardt."""
    rd, rs, cost = trial_costs(geo, y, frame, alpha_x, alpha_y, projection)
    n = len(geo)
    return LmState(frame, torch.log(alpha_x), torch.log(alpha_y), rd, rs, cost,
                   torch.zeros(n, dtype=torch.long, device=y.device),
                   torch.zeros(n, dtype=torch.bool, device=y.device))


def levenberg_marquardt(geo: PointGeometry, y: torch.Tensor, state: LmState,
                        settings: LmSettings = LmSettings(),
                        cancel: Callable[[], bool] | None = None,
                        projection: torch.Tensor | None = None) -> LmState:
    """Refine ``state`` for every point; returns the final state (same order).

    ``y`` is (N, c), the lumitexels; with ``projection`` (k, c) it is (N, k), measurements
    ``projection @ lumitexel``, and the fit minimises the residual of those instead.
    On the CPU the compiled per-point loop of lm_kernel runs instead.
    """
    # a point that fits to (about) the float precision is done
    exact = max((10.0 * torch.finfo(y.dtype).eps) ** 2, settings.good_enough ** 2)
    if uses_kernels(y.device):
        return _compiled(geo, y, state, settings, cancel, exact, projection)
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
        delta = -torch.linalg.solve(a + 1e-30 * eye, gw)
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
        done = (accept & small) | (reject & ((lam[work] > settings.lambda_max) | (moved <= settings.xtol)))
        done |= accept & (cost_t <= exact * yy[work])
        state.converged[work[done]] = True
    return state


def _compiled(geo: PointGeometry, y: torch.Tensor, state: LmState, settings: LmSettings,
              cancel: Callable[[], bool] | None, exact: float, projection: torch.Tensor | None) -> LmState:
    """levenberg_marquardt by lm_kernel.lm_points: blocks of points over threads."""
    n = len(geo)
    arrays = geo.kernel_arrays()
    yn = y.contiguous().numpy()
    pt = projection_for_kernels(projection)
    s = np.zeros(12)
    s[[lm_kernel.LO, lm_kernel.HI]] = math.log(settings.alpha_min), math.log(settings.alpha_max)
    s[lm_kernel.NZ_MIN], s[lm_kernel.MAX_IT] = settings.normal_z_min, settings.max_iterations
    s[lm_kernel.FTOL], s[lm_kernel.XTOL] = settings.ftol, settings.xtol
    s[lm_kernel.LAM0], s[lm_kernel.LAM_MAX] = settings.lambda_init, settings.lambda_max
    s[lm_kernel.MAX_ROT], s[lm_kernel.MAX_LA] = settings.max_rotation, settings.max_log_alpha_step
    s[lm_kernel.EXACT] = exact
    frames = state.frame.to(torch.float64).contiguous().numpy().copy()
    values = torch.stack([state.log_ax, state.log_ay, state.rho_d, state.rho_s, state.cost],
                         dim=1).to(torch.float64)
    states = torch.cat([values, state.iterations.unsqueeze(1).to(torch.float64),
                        state.converged.unsqueeze(1).to(torch.float64)], dim=1).contiguous().numpy().copy()
    idx = np.arange(n, dtype=np.int64)
    threads = torch.get_num_threads()
    step = max(16, COMPILED_BLOCK_ELEMENTS // max(1, arrays[3].shape[1]))
    for start in range(0, n, step):
        if cancel is not None and cancel():
            raise CancelledError("fitting cancelled")
        block = slice(start, min(n, start + step))

        def run(part: slice, block: slice = block) -> None:
            rows = idx[block][part]
            lm_kernel.lm_points(rows, *arrays, yn, pt, s, frames[block][part], states[block][part])

        parallel_points(run, block.stop - block.start, threads, balance=True)
    dt = y.dtype
    out = torch.from_numpy(states)
    state.frame = torch.from_numpy(frames).to(dt)
    state.log_ax, state.log_ay = out[:, 0].to(dt), out[:, 1].to(dt)
    state.rho_d, state.rho_s, state.cost = out[:, 2].to(dt), out[:, 3].to(dt), out[:, 4].to(dt)
    state.iterations = out[:, 5].to(torch.long)
    state.converged = out[:, 6] > 0
    return state
