"""The per-point least-squares problem of the fitter, in torch: what every engine shares.

:func:`project` views the model's terms through linear measurements (the refinement
against photographs); :func:`solve_albedo` gives the exact-NNLS albedos and cost of a
trial frame and roughness. The engines (:mod:`pipeline.fit.engines`) evaluate trials and
normal equations their own way.
"""

from __future__ import annotations

import torch

from pipeline.fit.model import Terms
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
