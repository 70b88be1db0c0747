"""The L-DAE loss, Eq. 5-7: L_auto on log(1 + m) plus the barrier that keeps patterns in [0, 1]."""

from __future__ import annotations

import torch

BARRIER_LAMBDA = 0.03
BARRIER_EPSILON = 0.005


def safe_log1p(m: torch.Tensor) -> torch.Tensor:
    """log(1 + m) for m >= 0 and m itself below 0 (the same value and slope at 0).

    Ground-truth lumitexels are nonnegative, but a decoder output can dip below zero
    (and below -1, where log(1 + m) is undefined). The linear continuation keeps the
    gradient alive there; for m >= 0 it is exactly Eq. 6's transform.
    """
    return torch.where(m >= 0, torch.log1p(m.clamp(min=0)), m)


def l_auto_per_sample(decoded: torch.Tensor, truth: torch.Tensor) -> torch.Tensor:
    """Eq. 6 per lumitexel: sum_j (log(1 + m_j) - log(1 + m_gt,j))^2, shape (N,)."""
    d = safe_log1p(decoded) - torch.log1p(truth.clamp(min=0))
    return torch.sum(d * d, dim=-1)


def l_auto(decoded: torch.Tensor, truth: torch.Tensor) -> torch.Tensor:
    """Eq. 6 averaged over the batch (the figure reported everywhere as L_auto)."""
    return l_auto_per_sample(decoded, truth).mean()


def barrier(w: torch.Tensor, epsilon: float = BARRIER_EPSILON) -> torch.Tensor:
    """Eq. 7 for each weight: near 0 inside [ε, 1-ε], rising to 2 outside [0, 1]."""
    return (torch.tanh((w - (1 - epsilon)) / epsilon) + torch.tanh((-w + epsilon) / epsilon) + 2)


def total_loss(decoded: torch.Tensor, truth: torch.Tensor, patterns: torch.Tensor | None,
               lam: float = BARRIER_LAMBDA, epsilon: float = BARRIER_EPSILON
               ) -> tuple[torch.Tensor, torch.Tensor]:
    """Eq. 5: (L, L_auto). ``patterns`` None (a frozen encoder) leaves the barrier out."""
    la = l_auto(decoded, truth)
    if patterns is None or lam == 0:
        return la, la
    return la + lam * barrier(patterns, epsilon).sum(), la
