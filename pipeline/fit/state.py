"""The state and settings of the per-point Levenberg–Marquardt fits (shared by every engine)."""

from __future__ import annotations

from dataclasses import dataclass

import torch


@dataclass(frozen=True)
class LmSettings:
    alpha_min: float = 0.005
    alpha_max: float = 0.6
    normal_z_min: float = 0.02  # the normal stays in the upper hemisphere (θ <= 88.9°)
    max_iterations: int = 40
    ftol: float = 1e-5  # converged when an accepted step lowers the cost by less than this (relative)
    xtol: float = 1e-4  # ... or moves every parameter by less than this (rad, ln α)
    lambda_init: float = 1e-2
    lambda_max: float = 1e8
    max_rotation: float = 0.35  # rad per step
    max_log_alpha_step: float = 1.0
    # a point whose relative residual ||r|| / ||y|| is at or below this is done: with noisy
    # data, the discrepancy principle (stop at the noise level, do not fit the noise)
    good_enough: float = 0.0
    # fit an isotropic lobe: ln αy moves with ln αx (start them equal) and the frame does not
    # turn about its normal (a model-selection alternative, pipeline.fit.refine)
    isotropic: bool = False


@dataclass
class LmState:
    frame: torch.Tensor  # (N, 3, 3) rows t, b, n
    log_ax: torch.Tensor
    log_ay: torch.Tensor
    rho_d: torch.Tensor
    rho_s: torch.Tensor
    cost: torch.Tensor  # (N,) squared residual
    iterations: torch.Tensor  # (N,) int
    converged: torch.Tensor  # (N,) bool

    def take(self, idx: torch.Tensor) -> LmState:
        return LmState(*(getattr(self, f)[idx] for f in self.__dataclass_fields__))
