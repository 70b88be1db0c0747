"""What a fitting engine does: the two operations the fitter's LM needs, done its own way."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol

import torch

from pipeline.fit.model import PointGeometry
from pipeline.fit.state import LmSettings, LmState


class FitEngine(Protocol):
    """Trial costs and LM for points ``geo`` with targets ``y`` (N, c), or with
    ``projection`` (k, c) measurements ``y`` (N, k) = projection @ lumitexel.

    ``rows`` (M,): only those points of ``geo`` and ``y`` (the parameters and the results are
    the M points'), so that a caller taking a subset copies no geometry (10,240 LEDs x ~36
    bytes per point on kang2018)."""

    name: str
    chunk_elements: int  # points x LEDs the fitter hands over at once

    def trial_costs(self, geo: PointGeometry, y: torch.Tensor, frame: torch.Tensor, alpha_x: torch.Tensor,
                    alpha_y: torch.Tensor, projection: torch.Tensor | None = None,
                    rows: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """ρd, ρs (exact NNLS) and the squared residual of every point at these parameters."""
        ...

    def levenberg_marquardt(self, geo: PointGeometry, y: torch.Tensor, state: LmState,
                            settings: LmSettings, cancel: Callable[[], bool] | None,
                            projection: torch.Tensor | None, exact: float,
                            rows: torch.Tensor | None = None) -> LmState:
        """Refine ``state`` (same order); a point whose cost is <= exact ||y||² is done.
        Raises CancelledError when ``cancel()`` turns true."""
        ...

    def colour_fit(self, geo: PointGeometry, rgb: torch.Tensor, frame: torch.Tensor, alpha_x: torch.Tensor,
                   alpha_y: torch.Tensor, projection: torch.Tensor | None = None) -> ColourFit:
        """Every channel's albedos of targets ``rgb`` (N, C, c) (with ``projection``: (N, C, k))
        at these parameters, the residual, and what the flags need."""
        ...


@dataclass
class ColourFit:
    """Per point at fixed frame and roughness: per-channel exact-NNLS albedos (N, C), the
    relative residual over all channels (N,), ‖Ms‖ (N,) of the specular basis per unit ρs, and
    (lumitexels only, else None) the lobe test's smallest s over the LEDs that see it (N,)."""

    rho_d: torch.Tensor
    rho_s: torch.Tensor
    residual: torch.Tensor
    spec_norm: torch.Tensor
    lobe_s_min: torch.Tensor | None
