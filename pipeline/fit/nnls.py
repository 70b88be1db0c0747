"""Closed-form nonnegative least squares in two unknowns, batched.

min ||x1 a + x2 b - y||² subject to x1, x2 >= 0 has its minimum either at the
unconstrained solution (when both are >= 0), on one of the two axes, or at 0; all four
candidates are cheap, so each point takes the feasible one of lowest cost. Exact, no
iterations: this is what makes re-solving the albedos at every trial step affordable.
"""

from __future__ import annotations

import torch


def gram(md: torch.Tensor, ms: torch.Tensor, y: torch.Tensor) -> tuple[torch.Tensor, ...]:
    """Inner products A = a·a, B = a·b, C = b·b and p = a·y, q = b·y over the last axis.

    ``y`` may carry extra leading channels: (N, c) or (N, k, c) gives p, q of (N,) or (N, k).
    """
    basis = torch.stack([md, ms], dim=1)  # (N, 2, c)
    g = torch.bmm(basis, basis.transpose(1, 2))  # (N, 2, 2)
    yy = y if y.ndim == 3 else y.unsqueeze(1)
    pq = torch.bmm(yy, basis.transpose(1, 2))  # (N, k, 2)
    p, q = pq[..., 0], pq[..., 1]
    if y.ndim == 2:
        p, q = p.squeeze(1), q.squeeze(1)
    return g[:, 0, 0], g[:, 0, 1], g[:, 1, 1], p, q


def nnls2(a: torch.Tensor, b: torch.Tensor, c: torch.Tensor, p: torch.Tensor, q: torch.Tensor
          ) -> tuple[torch.Tensor, torch.Tensor]:
    """x1, x2 >= 0 minimising x1² a + 2 x1 x2 b + x2² c - 2 (x1 p + x2 q) (any shape, broadcast)."""
    if p.ndim > a.ndim:
        a, b, c = a.unsqueeze(-1), b.unsqueeze(-1), c.unsqueeze(-1)
    tiny = torch.finfo(a.dtype).tiny
    det = a * c - b * b
    scale = torch.clamp(a * c, min=tiny)
    ok_det = det > 1e-7 * scale
    det_safe = torch.where(ok_det, det, torch.ones_like(det))
    u1 = (c * p - b * q) / det_safe
    u2 = (a * q - b * p) / det_safe
    interior = ok_det & (u1 >= 0) & (u2 >= 0)
    x1_only = torch.clamp(p / torch.clamp(a, min=tiny), min=0) * (a > tiny)
    x2_only = torch.clamp(q / torch.clamp(c, min=tiny), min=0) * (c > tiny)
    # cost relative to ||y||²: -p x1 for the x1-axis optimum, -q x2 for the x2-axis one
    use_1 = x1_only * p >= x2_only * q
    x1 = torch.where(interior, u1, torch.where(use_1, x1_only, torch.zeros_like(u1)))
    x2 = torch.where(interior, u2, torch.where(use_1, torch.zeros_like(u2), x2_only))
    return x1, x2
