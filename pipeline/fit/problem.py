"""The per-point least-squares problems of one LM run, and the two things LM asks of them.

LM needs, for the points still in its working set, (1) the exact-NNLS albedos and cost
of a trial frame and roughness and (2) the normal equations JᵀJ, Jᵀr at the current
parameters. On the CPU without a measurement projection these come from the fused
kernels of :mod:`pipeline.fit.kernels`, which read the points' geometry in place
through row indices; otherwise (CUDA, a projection, numba missing) from the torch model,
which works on compacted copies of the working set.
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


def uses_kernels(device: torch.device, projection: torch.Tensor | None) -> bool:
    """Whether LM on ``device`` evaluates through the fused kernels."""
    return projection is None and device.type == "cpu" and kernels.available()


class PointProblems:
    """Targets ``y`` (N, c) (or measurements (N, k) with ``projection``) of points ``geo``.

    The working set starts as all N points; :meth:`keep` narrows it. Every method takes
    and returns tensors aligned with the current working set.
    """

    def __init__(self, geo: PointGeometry, y: torch.Tensor, projection: torch.Tensor | None = None):
        self.projection = projection
        self.fused = uses_kernels(geo.wi.device, projection)
        self.geo, self.y = geo, y
        if self.fused:
            self._arrays = tuple(a.contiguous().numpy() for a in
                                 (geo.wi, geo.h, geo.wo, geo.led_factor, geo.spec_factor))
            self._y = y.contiguous().numpy()
            self.rows = np.arange(len(geo), dtype=np.int64)

    def __len__(self) -> int:
        return int(self.rows.shape[0]) if self.fused else len(self.geo)

    def keep(self, idx: torch.Tensor) -> None:
        """Narrow the working set to its entries ``idx``."""
        if self.fused:
            self.rows = self.rows[idx.numpy()]
        else:
            self.geo, self.y = self.geo.select(idx), self.y[idx]

    def trial(self, frame: torch.Tensor, alpha_x: torch.Tensor, alpha_y: torch.Tensor
              ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """ρd, ρs (exact NNLS) and the squared residual at the given frames and roughness."""
        if not self.fused:
            terms = project(evaluate(self.geo, frame, alpha_x, alpha_y), self.projection)
            return solve_albedo(terms, self.y)
        n, dt = len(self), frame.dtype
        out = np.empty((n, 6))
        # parameters in float64 (as in the compiled LM): one compiled variant per geometry dtype
        f, ax, ay = (t.to(torch.float64).contiguous().numpy() for t in (frame, alpha_x, alpha_y))

        def run(sl: slice) -> None:
            kernels.trial_gram_kernel(self.rows[sl], *self._arrays, f[sl], ax[sl], ay[sl], self._y, out[sl])

        kernels.parallel_points(run, n, torch.get_num_threads())
        a, b, c, p, q, yy = torch.from_numpy(out).unbind(1)
        rd, rs = nnls2(a, b, c, p, q)
        # from the float64 Gram entries: exact enough to rank trials at the noise-free optimum
        cost = yy - 2.0 * (rd * p + rs * q) + rd * rd * a + 2.0 * rd * rs * b + rs * rs * c
        return rd.to(dt), rs.to(dt), torch.clamp(cost, min=0).to(dt)

    def normal_equations(self, sub: torch.Tensor | None, frame: torch.Tensor, alpha_x: torch.Tensor,
                         alpha_y: torch.Tensor, rho_d: torch.Tensor, rho_s: torch.Tensor
                         ) -> tuple[torch.Tensor, torch.Tensor]:
        """JᵀJ (n, 7, 7) and Jᵀr (n, 7) for the working-set entries ``sub`` (None: all)."""
        if not self.fused:
            geo = self.geo if sub is None else self.geo.select(sub)
            y = self.y if sub is None else self.y[sub]
            terms = project(evaluate(geo, frame, alpha_x, alpha_y, rho_d, rho_s), self.projection)
            assert terms.jac is not None
            r = rho_d.unsqueeze(-1) * terms.md + rho_s.unsqueeze(-1) * terms.ms - y
            jac = terms.jac
            return torch.bmm(jac, jac.transpose(1, 2)), torch.bmm(jac, r.unsqueeze(-1)).squeeze(-1)
        rows = self.rows if sub is None else self.rows[sub.numpy()]
        n, dt = rows.shape[0], frame.dtype
        jtj, g = np.empty((n, 7, 7)), np.empty((n, 7))
        f, ax, ay, rd, rs = (t.to(torch.float64).contiguous().numpy()
                             for t in (frame, alpha_x, alpha_y, rho_d, rho_s))

        def run(sl: slice) -> None:
            kernels.normal_equations_kernel(rows[sl], *self._arrays, f[sl], ax[sl], ay[sl], rd[sl], rs[sl],
                                            self._y, jtj[sl], g[sl])

        kernels.parallel_points(run, n, torch.get_num_threads())
        return torch.from_numpy(jtj).to(dt), torch.from_numpy(g).to(dt)
