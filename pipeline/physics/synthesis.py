"""Training-sample synthesis (Sec. 5.2): random GGX BRDFs, frames and positions, rendered.

Distributions of the paper: n uniform (in solid angle) on the upper hemisphere of the
sample plane, t a uniformly random unit vector ⟂ n, position uniform in the rig's valid
sample region, ρd and ρs uniform in [0, 1], αx and αy log-uniform in [0.006, 0.5].
Variants: isotropic (αx = αy) and i.i.d. draws from given SVBRDF maps (Fig. 9).

The stream is seeded and generated on the fly (CPU or CUDA), so training needs no stored
data set.
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from dataclasses import dataclass, fields

import numpy as np
import torch

from pipeline.physics.brdf import ALPHA_MAX, ALPHA_MIN
from pipeline.physics.lumitexel import RigTensors, render_lumitexels
from pipeline.physics.rig import Rig, SampleRegion

DISTRIBUTIONS = ("anisotropic", "isotropic", "maps")


@dataclass
class BrdfParams:
    """Per-point parameters of the BRDF and local frame, all (N, ...) tensors."""

    position: torch.Tensor  # (N, 3) mm, z = 0
    normal: torch.Tensor  # (N, 3) unit, upper hemisphere
    tangent: torch.Tensor  # (N, 3) unit, ⟂ normal
    rho_d: torch.Tensor  # (N,)
    rho_s: torch.Tensor  # (N,)
    alpha_x: torch.Tensor  # (N,)
    alpha_y: torch.Tensor  # (N,)

    def __len__(self) -> int:
        return int(self.position.shape[0])

    def to(self, device: str | torch.device | None = None, dtype: torch.dtype | None = None
           ) -> BrdfParams:
        return BrdfParams(**{f.name: getattr(self, f.name).to(device=device, dtype=dtype)
                             for f in fields(self)})

    def numpy(self) -> dict[str, np.ndarray]:
        return {f.name: getattr(self, f.name).detach().cpu().numpy() for f in fields(self)}

    def render(self, rig: RigTensors) -> torch.Tensor:
        return render_lumitexels(rig, self.position, self.normal, self.tangent, self.rho_d,
                                 self.rho_s, self.alpha_x, self.alpha_y)


def _uniform(n: int, gen: torch.Generator, device: torch.device, dtype: torch.dtype
             ) -> torch.Tensor:
    # Draw on the CPU generator and move: the stream is identical on every device.
    return torch.rand(n, generator=gen, dtype=torch.float64).to(device=device, dtype=dtype)


def sample_hemisphere(n: int, gen: torch.Generator, device: torch.device, dtype: torch.dtype
                      ) -> torch.Tensor:
    """Unit vectors uniform in solid angle on z > 0."""
    z = _uniform(n, gen, device, dtype)
    phi = 2 * math.pi * _uniform(n, gen, device, dtype)
    s = torch.sqrt(torch.clamp(1 - z * z, min=0))
    return torch.stack([s * torch.cos(phi), s * torch.sin(phi), z], dim=-1)


def perpendicular_basis(normal: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Two unit vectors spanning the plane ⟂ normal (continuous away from n = -z)."""
    nx, ny, nz = normal.unbind(-1)
    a = 1.0 / (1.0 + nz)
    b = -nx * ny * a
    u = torch.stack([1.0 - nx * nx * a, b, -nx], dim=-1)
    v = torch.stack([b, 1.0 - ny * ny * a, -ny], dim=-1)
    return u, v


def sample_tangent(normal: torch.Tensor, gen: torch.Generator) -> torch.Tensor:
    """A uniformly random unit vector ⟂ normal (normal in the upper hemisphere)."""
    theta = 2 * math.pi * _uniform(normal.shape[0], gen, normal.device, normal.dtype)
    u, v = perpendicular_basis(normal)
    return torch.cos(theta)[:, None] * u + torch.sin(theta)[:, None] * v


def sample_positions(n: int, region: SampleRegion, gen: torch.Generator, device: torch.device,
                     dtype: torch.dtype) -> torch.Tensor:
    x = (_uniform(n, gen, device, dtype) - 0.5) * region.size[0] + region.center[0]
    y = (_uniform(n, gen, device, dtype) - 0.5) * region.size[1] + region.center[1]
    return torch.stack([x, y, torch.zeros_like(x)], dim=-1)


def sample_log_uniform(n: int, low: float, high: float, gen: torch.Generator,
                       device: torch.device, dtype: torch.dtype) -> torch.Tensor:
    u = _uniform(n, gen, device, dtype)
    return torch.exp(math.log(low) + u * (math.log(high) - math.log(low)))


def sample_parameters(
    n: int,
    region: SampleRegion,
    gen: torch.Generator,
    device: str | torch.device = "cpu",
    dtype: torch.dtype = torch.float32,
    isotropic: bool = False,
) -> BrdfParams:
    """n random BRDFs and frames with the distributions of Sec. 5.2."""
    dev = torch.device(device)
    normal = sample_hemisphere(n, gen, dev, dtype)
    tangent = sample_tangent(normal, gen)
    position = sample_positions(n, region, gen, dev, dtype)
    rho_d = _uniform(n, gen, dev, dtype)
    rho_s = _uniform(n, gen, dev, dtype)
    alpha_x = sample_log_uniform(n, ALPHA_MIN, ALPHA_MAX, gen, dev, dtype)
    alpha_y = alpha_x.clone() if isotropic else sample_log_uniform(n, ALPHA_MIN, ALPHA_MAX, gen,
                                                                   dev, dtype)
    return BrdfParams(position, normal, tangent, rho_d, rho_s, alpha_x, alpha_y)


def sample_from_maps(
    maps: dict[str, np.ndarray],
    n: int,
    region: SampleRegion,
    gen: torch.Generator,
    device: str | torch.device = "cpu",
    dtype: torch.dtype = torch.float32,
) -> BrdfParams:
    """Fig. 9 variant: each parameter drawn i.i.d. from the texels of SVBRDF maps.

    ``maps`` holds per-texel arrays ``normal`` (H, W, 3), ``tangent`` (H, W, 3),
    ``rho_d`` and ``rho_s`` (H, W) or (H, W, 3) (grey = channel mean), ``alpha_x``,
    ``alpha_y`` (H, W). The frame (normal with its tangent) is drawn as one unit;
    positions are uniform in the region, as in the paper.
    """
    dev = torch.device(device)

    def flat(name: str, channels: int) -> np.ndarray:
        a = np.asarray(maps[name], dtype=np.float64)
        if channels == 1 and a.ndim == 3:
            a = a.mean(axis=-1)
        return a.reshape(-1, channels) if channels > 1 else a.reshape(-1)

    def draw(count: int) -> torch.Tensor:
        return torch.randint(0, count, (n,), generator=gen)

    normal = flat("normal", 3)
    texels = normal.shape[0]
    frame_idx = draw(texels).numpy()
    out: dict[str, torch.Tensor] = {}
    for name in ("rho_d", "rho_s", "alpha_x", "alpha_y"):
        out[name] = torch.as_tensor(flat(name, 1)[draw(texels).numpy()])
    n_t = torch.as_tensor(normal[frame_idx])
    t_t = torch.as_tensor(flat("tangent", 3)[frame_idx])
    position = sample_positions(n, region, gen, dev, torch.float64)
    params = BrdfParams(position, n_t, t_t, out["rho_d"], out["rho_s"], out["alpha_x"],
                        out["alpha_y"])
    return params.to(dev, dtype)


class LumitexelStream:
    """An endless, seeded stream of (parameters, lumitexels) batches rendered on the fly.

    Two streams with the same rig, seed and settings yield the same batches on any
    device (random numbers are drawn on the CPU in float64).
    """

    def __init__(
        self,
        rig: Rig,
        batch_size: int,
        seed: int = 0,
        device: str | torch.device = "cpu",
        dtype: torch.dtype = torch.float32,
        distribution: str = "anisotropic",
        maps: dict[str, np.ndarray] | None = None,
    ) -> None:
        if distribution not in DISTRIBUTIONS:
            raise ValueError(f"distribution must be one of {DISTRIBUTIONS}, got {distribution!r}")
        if distribution == "maps" and maps is None:
            raise ValueError("the 'maps' distribution needs SVBRDF maps")
        self.rig = rig
        self.tensors = RigTensors.from_rig(rig, device, dtype)
        self.batch_size = batch_size
        self.device = torch.device(device)
        self.dtype = dtype
        self.distribution = distribution
        self.maps = maps
        self.generator = torch.Generator().manual_seed(seed)

    def sample(self, n: int) -> BrdfParams:
        if self.distribution == "maps":
            assert self.maps is not None
            return sample_from_maps(self.maps, n, self.rig.sample_region, self.generator,
                                    self.device, self.dtype)
        return sample_parameters(n, self.rig.sample_region, self.generator, self.device,
                                 self.dtype, isotropic=self.distribution == "isotropic")

    def next_batch(self) -> tuple[BrdfParams, torch.Tensor]:
        params = self.sample(self.batch_size)
        with torch.no_grad():
            return params, params.render(self.tensors)

    def __iter__(self) -> Iterator[tuple[BrdfParams, torch.Tensor]]:
        while True:
            yield self.next_batch()


def fixed_set(rig: Rig, n: int, seed: int, device: str | torch.device = "cpu",
              distribution: str = "anisotropic", batch: int = 4096) -> torch.Tensor:
    """A reproducible set of n lumitexels (validation / evaluation), (n, c) float32."""
    stream = LumitexelStream(rig, batch, seed=seed, device=device, distribution=distribution)
    parts, left = [], n
    while left > 0:
        params = stream.sample(min(batch, left))
        with torch.no_grad():
            parts.append(params.render(stream.tensors))
        left -= len(params)
    return torch.cat(parts)
