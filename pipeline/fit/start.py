"""Robust starting points: candidate normals from the lumitexel, several roughnesses.

Dividing the lumitexel by the LED factor (power, LED emission angle, 1/r²) leaves the
BRDF times cos θi. Its peak LED gives two normal candidates: the half vector between that
LED and the camera (the highlight of a glossy point) and the LED direction itself (the
cosine peak of a matte point); the z axis is a third. Each normal is combined with a few
isotropic roughnesses; every candidate is scored by its cost with optimal NNLS albedos and
the best one per point is kept. Candidates are cheap (one forward evaluation each).
"""

from __future__ import annotations

import torch

from pipeline.fit.engines import FitEngine
from pipeline.fit.lm import LmSettings, LmState, initial_state
from pipeline.fit.model import PointGeometry

START_ALPHAS = (0.012, 0.04, 0.12, 0.35)


def perpendicular(normal: torch.Tensor) -> torch.Tensor:
    """A unit vector ⟂ normal, continuous on the upper hemisphere (as pipeline.physics.synthesis)."""
    nx, ny, nz = normal.unbind(-1)
    a = 1.0 / (1.0 + nz)
    return torch.stack([1.0 - nx * nx * a, -nx * ny * a, -nx], dim=-1)


def frame_from(normal: torch.Tensor, tangent: torch.Tensor | None = None) -> torch.Tensor:
    n = normal / torch.linalg.vector_norm(normal, dim=-1, keepdim=True)
    t = perpendicular(n) if tangent is None else tangent
    t = t - torch.sum(t * n, dim=-1, keepdim=True) * n
    t = t / torch.clamp(torch.linalg.vector_norm(t, dim=-1, keepdim=True), min=1e-12)
    return torch.stack([t, torch.linalg.cross(n, t, dim=-1), n], dim=1)


def _lift(n: torch.Tensor, z_min: float) -> torch.Tensor:
    """Push a candidate normal into the allowed hemisphere."""
    n = n.clone()
    n[:, 2] = torch.clamp(n[:, 2], min=z_min * 1.5)
    return n / torch.linalg.vector_norm(n, dim=-1, keepdim=True)


def candidate_normals(geo: PointGeometry, y: torch.Tensor, z_min: float) -> list[torch.Tensor]:
    fl = geo.led_factor
    usable = fl >= 0.05 * fl.amax(dim=-1, keepdim=True)
    ratio = torch.where(usable, y / torch.clamp(fl, min=1e-30), torch.full_like(y, -1.0))
    peak = ratio.argmax(dim=-1)
    idx = peak.view(-1, 1, 1).expand(-1, 3, 1)
    n_half = torch.gather(geo.h, 2, idx).squeeze(-1)
    n_led = torch.gather(geo.wi, 2, idx).squeeze(-1)
    n_z = torch.zeros_like(n_half)
    n_z[:, 2] = 1.0
    return [_lift(n_half, z_min), _lift(n_led, z_min), n_z]


def ranked_starts(geo: PointGeometry, y: torch.Tensor, settings: LmSettings,
                  alphas: tuple[float, ...] = START_ALPHAS, engine: FitEngine | None = None) -> list[LmState]:
    """Per candidate normal, its best roughness start; sorted per point, lowest cost first.

    Entry 0 is each point's best start; the others are its fall-backs with other normals.
    """
    per_normal: list[LmState] = []
    for normal in candidate_normals(geo, y, settings.normal_z_min):
        frame = frame_from(normal)
        best: LmState | None = None
        for a in alphas:
            alpha = torch.full((len(geo),), a, dtype=y.dtype, device=y.device)
            s = initial_state(geo, y, frame, alpha, alpha, engine=engine)
            if best is None:
                best = s
            else:
                keep_lower_cost(best, s)
        assert best is not None
        per_normal.append(best)
    costs = torch.stack([s.cost for s in per_normal])  # (K, N)
    order = torch.argsort(costs, dim=0)
    ranked = []
    for rank in range(len(per_normal)):
        pick = order[rank]
        out = per_normal[0].take(torch.arange(len(geo), device=y.device))
        for k, s in enumerate(per_normal):
            m = pick == k
            for f in _FIELDS:
                getattr(out, f)[m] = getattr(s, f)[m]
        ranked.append(out)
    return ranked


def keep_lower_cost(best: LmState, candidate: LmState) -> None:
    """``best`` takes ``candidate``'s start wherever that costs less (in place, per point)."""
    lower = candidate.cost < best.cost
    for f in _FIELDS:
        getattr(best, f)[lower] = getattr(candidate, f)[lower]


def best_start(geo: PointGeometry, y: torch.Tensor, settings: LmSettings,
               alphas: tuple[float, ...] = START_ALPHAS) -> LmState:
    """The lowest-cost candidate per point, as an LM state."""
    return ranked_starts(geo, y, settings, alphas)[0]


_FIELDS = ("frame", "log_ax", "log_ay", "rho_d", "rho_s", "cost")
