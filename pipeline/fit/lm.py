"""Box-constrained Levenberg–Marquardt over (frame, ln αx, ln αy, ρd, ρs), per point.

Each point is its own 7-parameter problem. How the points are stepped is the engine's
business (:mod:`pipeline.fit.engines`: compiled per point on the CPU, batched tensors
elsewhere); both follow the same rules: damped normal equations (JᵀJ + λ diag JᵀJ) δ =
-Jᵀr, the frame rotated by δω in its own axes, ln α clipped to its box with a roughness on
its bound held when the step pushes out, albedos re-solved exactly by NNLS for every
trial, a step accepted only when the true constrained cost falls, λ adapted per point,
and early stop per point.
"""

from __future__ import annotations

from collections.abc import Callable

import torch

from pipeline.fit.engines import FitEngine, select_engine
from pipeline.fit.model import PointGeometry
from pipeline.fit.state import LmSettings, LmState

__all__ = ["LmSettings", "LmState", "initial_state", "levenberg_marquardt"]


def initial_state(geo: PointGeometry, y: torch.Tensor, frame: torch.Tensor, alpha_x: torch.Tensor,
                  alpha_y: torch.Tensor, projection: torch.Tensor | None = None,
                  engine: FitEngine | None = None, rows: torch.Tensor | None = None) -> LmState:
    """The state at a given frame and roughness, with optimal albedos; see levenberg_marquardt.

    ``engine``: the caller's choice (a fit chooses once); None selects one for ``y``'s device.
    ``rows``: as levenberg_marquardt's.
    """
    engine = engine or select_engine(y.device)
    rd, rs, cost = engine.trial_costs(geo, y, frame, alpha_x, alpha_y, projection, rows)
    n = len(geo) if rows is None else int(rows.numel())
    return LmState(frame, torch.log(alpha_x), torch.log(alpha_y), rd, rs, cost,
                   torch.zeros(n, dtype=torch.long, device=y.device),
                   torch.zeros(n, dtype=torch.bool, device=y.device))


def levenberg_marquardt(geo: PointGeometry, y: torch.Tensor, state: LmState,
                        settings: LmSettings | None = None,
                        cancel: Callable[[], bool] | None = None,
                        projection: torch.Tensor | None = None,
                        engine: FitEngine | None = None, rows: torch.Tensor | None = None) -> LmState:
    """Refine ``state`` for every point; returns the final state (same order).

    ``y`` is (N, c), the lumitexels; with ``projection`` (k, c) it is (N, k), measurements
    ``projection @ lumitexel``, and the fit minimises the residual of those instead.
    ``rows`` (M,): fit only those points of ``geo`` and ``y``; ``state`` is then the M points'
    (a subset without copying the geometry).
    """
    settings = settings or LmSettings()
    # a point that fits to (about) the float precision is done
    exact = max((10.0 * torch.finfo(y.dtype).eps) ** 2, settings.good_enough ** 2)
    engine = engine or select_engine(y.device)
    return engine.levenberg_marquardt(geo, y, state, settings, cancel, projection, exact, rows)
