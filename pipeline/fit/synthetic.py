"""Synthetic fitting problems with known answers: Sec. 5.2 parameters rendered by the renderer.

Used by the accuracy tests and ``lumistage bench fit``. Rendering is in float64 (then
float32, as decoded lumitexels are), so "noise-free" means float32 rounding only; noise
is multiplicative Gaussian per entry, ``m (1 + σ ε)``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from pipeline.physics.lumitexel import RigTensors
from pipeline.physics.rig import Rig
from pipeline.physics.synthesis import sample_parameters


@dataclass
class SyntheticSet:
    truth: dict[str, np.ndarray]  # position, normal, tangent, rho_d, rho_s, alpha_x, alpha_y
    lumitexels: np.ndarray  # (N, c) float32
    positions: np.ndarray  # (N, 3) float32

    @property
    def visible(self) -> np.ndarray:
        """Points with any light at all (a normal facing away from the camera gives zeros)."""
        return np.asarray(np.abs(self.lumitexels).max(axis=-1) > 0)


def synthetic_set(rig: Rig, n: int, seed: int = 0, noise: float = 0.0) -> SyntheticSet:
    gen = torch.Generator().manual_seed(seed)
    params = sample_parameters(n, rig.sample_region, gen, dtype=torch.float64)
    with torch.no_grad():
        m = params.render(RigTensors.from_rig(rig, "cpu", torch.float64))
        if noise > 0:
            m = m * (1.0 + noise * torch.randn(m.shape, generator=gen, dtype=torch.float64))
    truth = params.numpy()
    return SyntheticSet(truth, m.numpy().astype(np.float32), truth["position"].astype(np.float32))
