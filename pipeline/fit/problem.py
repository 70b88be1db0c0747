"""The per-point least-squares problems of the fitter, and what LM asks of them.

Two things are needed: (1) the exact-NNLS albedos and cost of a trial frame and
roughness, for starts and LM steps, and (2) the normal equations JᵀJ, Jᵀr at the current
parameters. On the CPU, :func:`trial_costs` uses the fused kernels of
:mod:`pipeline.fit.kernels` and LM runs compiled per point (:mod:`pipeline.fit.lm_kernel`),
with or without a measurement projection; elsewhere (CUDA, numba missing or switched
off) :class:`PointProblems` evaluates both with the torch model for the batched loop, on
compacted copies of its working set.
"""

from __future__ import annotations

import numpy as np
import torch

from pipeline.fit import kernels
from pipeline.fit.model import PointGeometry, Terms, evaluate
from pipeline.fit.nnls import gram, nnls2


def project(terms: Terms, projection: torch.Tensor | None) -> Terms:
    """The terms seen through linear measurements ``projection`` (k, c): (N, c) -> (N, k)."""
    if projection is None:
        return terms
    pt = projection.t()
    jac = None if terms.jac is None else torch.matmul(terms.jac, pt)
    return Terms(terms.md @ pt, terms.ms @ pt, jac)


def solve_albedo(terms: Terms, y: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Optimal ρd, ρs >= 0 for fixed bases and the resulting squared residual."""
    a, b, c, p, q = gram(terms.md, terms.ms, y)
    rd, rs = nnls2(a, b, c, p, q)
    r = rd.unsqueeze(-1) * terms.md + rs.unsqueeze(-1) * terms.ms - y
    return rd, rs, torch.sum(r * r, dim=-1)


def uses_kernels(device: torch.device) -> bool:
    """Whether fits on ``device`` evaluate through the fused kernels."""
    return device.type == "cpu" and kernels.available()


def projection_for_kernels(projection: torch.Tensor | None) -> np.ndarray:
    """Wᵀ (c, k) as the kernels take it, float64; shape (0, 0) for no projection."""
    if projection is None:
        return np.zeros((0, 0))
    return projection.t().to(torch.float64).contiguous().numpy()


def trial_costs(geo: PointGeometry, y: torch.Tensor, frame: torch.Tensor, alpha_x: torch.Tensor,
                alpha_y: torch.Tensor, projection: torch.Tensor | None = None
                ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """ρd, ρs (exact NNLS) and the squared residual of every point at the given parameters."""
    if not uses_kernels(y.device):
        return solve_albedo(project(evaluate(geo, frame, alpha_x, alpha_y), projection), y)
    n, dt = len(geo), frame.dtype
    arrays = geo.kernel_arrays()
    yn = y.contiguous().numpy()
    rows = np.arange(n, dtype=np.int64)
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
