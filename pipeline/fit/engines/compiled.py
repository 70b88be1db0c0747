"""The compiled CPU engine: numba kernels, each point its own compiled LM loop.

:mod:`pipeline.fit.kernels` evaluates the model, its Gram entries and normal equations
fused (no (N, 7, c) Jacobian in memory); :mod:`pipeline.fit.lm_kernel` runs the same step
rules as the batched torch engine per point, so converged points cost nothing. Threads
take blocks of points.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np
import torch

from pipeline.errors import CancelledError
from pipeline.fit import kernels, lm_kernel
from pipeline.fit.engines.base import ColourFit
from pipeline.fit.kernels import parallel_points
from pipeline.fit.model import PointGeometry
from pipeline.fit.nnls import nnls2
from pipeline.fit.state import LmSettings, LmState

# points x LEDs per block of the compiled loop; cancel() is polled between blocks, which
# take at most ~0.3 s (40 iterations at ~15 ns per LED and iteration)
COMPILED_BLOCK_ELEMENTS = 1 << 19


def projection_for_kernels(projection: torch.Tensor | None) -> np.ndarray:
    """Wᵀ (c, k) as the kernels take it, float32; shape (0, 0) for no projection.

    float32 loses nothing of W (the uint8 patterns / 255 times saturation weights are float32
    already) and halves what the projected kernels stream per point and iteration (10,240 x
    32 x 4 B = 1.3 MB on kang2018); they project each LED block in float32 and sum the blocks
    in float64 (kernels._add_block)."""
    if projection is None:
        return np.zeros((0, 0), np.float32)
    return projection.t().to(torch.float32).contiguous().numpy()


def _row_indices(rows: torch.Tensor | None, n: int) -> np.ndarray:
    """The kernels' point indices: ``rows`` (int64), or every one of the ``n`` points."""
    if rows is None:
        return np.arange(n, dtype=np.int64)
    return rows.to(torch.int64).contiguous().numpy()


class CompiledCpuEngine:
    """LM and trial costs through the fused numba kernels, on the CPU."""

    name = "compiled-cpu"
    # points x LEDs fitted together (the kernels keep only the ~36 bytes of geometry per
    # entry, ~150 MB): bigger batches than the torch model's, fewer LM iterations in all
    chunk_elements = 1 << 22

    def colour_fit(self, geo: PointGeometry, rgb: torch.Tensor, frame: torch.Tensor, alpha_x: torch.Tensor,
                   alpha_y: torch.Tensor, projection: torch.Tensor | None = None) -> ColourFit:
        """colour_kernel.colour_points (float64 Gram entries), then the per-channel NNLS in torch."""
        from pipeline.fit.colour_kernel import colour_points

        n, nc, dt = len(geo), rgb.shape[1], rgb.dtype
        arrays = geo.kernel_arrays()
        yn = rgb.contiguous().numpy()
        pt = projection_for_kernels(projection)
        f = frame.to(torch.float64).contiguous().numpy()
        alphas = torch.stack([alpha_x, alpha_y], dim=1).to(torch.float64).contiguous().numpy()
        out = np.empty((n, 3 + 3 * nc))
        s_min = np.empty(n if projection is None else 0)
        rows = np.arange(n, dtype=np.int64)

        def run(sl: slice) -> None:
            colour_points(rows[sl], *arrays, yn, pt, f[sl], alphas[sl], out[sl],
                          s_min[sl] if s_min.shape[0] else s_min)

        kernels.parallel_points(run, n, torch.get_num_threads())
        g = torch.from_numpy(out)
        a, b, c = g[:, 0:1], g[:, 1:2], g[:, 2:3]
        p, q, yy = g[:, 3::3], g[:, 4::3], g[:, 5::3]  # (n, C)
        rd, rs = nnls2(a, b, c, p, q)
        # the squared residual from the float64 Gram entries, per channel, summed over channels
        err = torch.clamp(yy - 2.0 * (rd * p + rs * q) + rd * rd * a + 2.0 * rd * rs * b + rs * rs * c, min=0)
        err, norm = torch.sqrt(err.sum(dim=1)), torch.sqrt(yy.sum(dim=1))
        residual = torch.where(norm > 0, err / torch.clamp(norm, min=1e-30), err)
        lobe = None if projection is not None else torch.from_numpy(s_min).to(dt)
        return ColourFit(rd.to(dt), rs.to(dt), residual.to(dt), torch.sqrt(g[:, 2]).to(dt), lobe)

    def trial_costs(self, geo: PointGeometry, y: torch.Tensor, frame: torch.Tensor, alpha_x: torch.Tensor,
                    alpha_y: torch.Tensor, projection: torch.Tensor | None = None,
                    rows: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        dt = frame.dtype
        arrays = geo.kernel_arrays()
        yn = y.contiguous().numpy()
        rows = _row_indices(rows, len(geo))
        n = rows.shape[0]
        out = np.empty((n, 6))
        pt = projection_for_kernels(projection)
        # parameters in float64 (as in the compiled LM): one compiled variant per geometry dtype
        f, ax, ay = (t.to(torch.float64).contiguous().numpy() for t in (frame, alpha_x, alpha_y))

        def run(sl: slice) -> None:
            kernels.trial_gram_kernel(rows[sl], *arrays, f[sl], ax[sl], ay[sl], yn, pt, out[sl])

        kernels.parallel_points(run, n, torch.get_num_threads())
        a, b, c, p, q, yy = torch.from_numpy(out).unbind(1)
        rd, rs = nnls2(a, b, c, p, q)
        # from the float64 Gram entries: exact enough to rank trials at the noise-free optimum
        cost = yy - 2.0 * (rd * p + rs * q) + rd * rd * a + 2.0 * rd * rs * b + rs * rs * c
        return rd.to(dt), rs.to(dt), torch.clamp(cost, min=0).to(dt)

    def levenberg_marquardt(self, geo: PointGeometry, y: torch.Tensor, state: LmState,
                            settings: LmSettings, cancel: Callable[[], bool] | None,
                            projection: torch.Tensor | None, exact: float,
                            rows: torch.Tensor | None = None) -> LmState:
        """lm_kernel.lm_points over blocks of points, the blocks split over threads."""
        idx = _row_indices(rows, len(geo))
        n = idx.shape[0]
        arrays = geo.kernel_arrays()
        yn = y.contiguous().numpy()
        pt = projection_for_kernels(projection)
        s = np.zeros(lm_kernel.NUM_SETTINGS)
        s[[lm_kernel.LO, lm_kernel.HI]] = math.log(settings.alpha_min), math.log(settings.alpha_max)
        s[lm_kernel.NZ_MIN], s[lm_kernel.MAX_IT] = settings.normal_z_min, settings.max_iterations
        s[lm_kernel.FTOL], s[lm_kernel.XTOL] = settings.ftol, settings.xtol
        s[lm_kernel.LAM0], s[lm_kernel.LAM_MAX] = settings.lambda_init, settings.lambda_max
        s[lm_kernel.MAX_ROT], s[lm_kernel.MAX_LA] = settings.max_rotation, settings.max_log_alpha_step
        s[lm_kernel.EXACT] = exact
        s[lm_kernel.ISO] = 1.0 if settings.isotropic else 0.0
        frames = state.frame.to(torch.float64).contiguous().numpy().copy()
        values = torch.stack([state.log_ax, state.log_ay, state.rho_d, state.rho_s, state.cost],
                             dim=1).to(torch.float64)
        counters = [state.iterations.unsqueeze(1).to(torch.float64),
                    state.converged.unsqueeze(1).to(torch.float64)]
        states = torch.cat([values, *counters], dim=1).contiguous().numpy().copy()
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
