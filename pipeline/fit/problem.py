"""The per-point least-squares problem of the fitter, in torch: what every engine shares.

:func:`project` views the model's terms through linear measurements (the refinement
against photographs); :func:`solve_albedo` gives the exact-NNLS albedos and cost of a
trial frame and roughness. The engines (:mod:`pipeline.fit.engines`) evaluate trials and
normal equations their own way.
"""

from __future__ import annotations

import torch

from pipeline.fit.model import PointGeometry, Terms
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


def colour_albedo(terms: Terms, rgb: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Per-channel NNLS ρd, ρs (n, 3) for fixed bases, and the relative RGB residual."""
    a, b, c, p, q = gram(terms.md, terms.ms, rgb)
    rho_d, rho_s = nnls2(a, b, c, p, q)
    model = rho_d.unsqueeze(-1) * terms.md.unsqueeze(1) + rho_s.unsqueeze(-1) * terms.ms.unsqueeze(1)
    err = torch.linalg.vector_norm((model - rgb).flatten(1), dim=-1)
    norm = torch.linalg.vector_norm(rgb.flatten(1), dim=-1)
    residual = torch.where(norm > 0, err / torch.clamp(norm, min=1e-30), err)
    return rho_d, rho_s, residual


def lobe_s_min(geo: PointGeometry, frame: torch.Tensor, ax: torch.Tensor, ay: torch.Tensor) -> torch.Tensor:
    """The smallest s = (h_x/αx)² + (h_y/αy)² + h_z² over the LEDs that light a point and see
    the lobe's side (inf where none): above 2, no LED sees the lobe above 1/4 of its peak."""
    hl = torch.bmm(frame, geo.h)
    wz = torch.bmm(frame[:, 2:3], geo.wi).squeeze(1)
    s = hl[:, 0] ** 2 / (ax * ax).unsqueeze(-1) + hl[:, 1] ** 2 / (ay * ay).unsqueeze(-1) + hl[:, 2] ** 2
    seen = (geo.led_factor > 0) & (wz > 0) & (hl[:, 2] > 0)
    return torch.where(seen, s, torch.full_like(s, float("inf"))).amin(dim=-1)
