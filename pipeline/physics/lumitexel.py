"""The lumitexel renderer: Eq. 1 and 4 of Kang et al. 2018 for every LED of a rig.

For a point p with local frame (t, b, n) and LED l at x_l with normal n_l,

    m_l = E_l · Ψ_l(cos θ_l) · f(ωi', ωo') · max(0, n·ωi) · max(0, -n_l·ωi) / r²

with ωi = (x_l - x_p) / r, r = |x_l - x_p|, ωo the direction to the camera centre and
m = 0 where n·ωo <= 0. Batched over points and LEDs in torch; large batches are cut
into chunks so a 10,240-LED rig never needs more than a bounded amount of memory.
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np
import torch

from pipeline.physics.brdf import F0, local_frame, to_local
from pipeline.physics.rig import Rig

# Upper bound on points x LEDs evaluated at once (each costs ~100 bytes of temporaries).
DEFAULT_CHUNK_ELEMENTS = 1 << 22
_PROFILE_SAMPLES = 257
_EPS = 1e-12


@dataclass(frozen=True)
class RigTensors:
    """The parts of a rig the renderer needs, as tensors on one device and dtype."""

    positions: torch.Tensor  # (c, 3) mm
    normals: torch.Tensor  # (c, 3)
    power: torch.Tensor  # (c,)
    camera_position: torch.Tensor  # (3,)
    profile_table: torch.Tensor | None  # (c, K) Ψ sampled at cos θ = k / (K - 1); None if ≡ 1

    @property
    def num_leds(self) -> int:
        return int(self.positions.shape[0])

    @property
    def device(self) -> torch.device:
        return self.positions.device

    @property
    def dtype(self) -> torch.dtype:
        return self.positions.dtype

    @classmethod
    def from_rig(
        cls, rig: Rig, device: str | torch.device = "cpu", dtype: torch.dtype = torch.float32
    ) -> RigTensors:
        def t(a: np.ndarray) -> torch.Tensor:
            return torch.as_tensor(np.asarray(a, dtype=np.float64), device=device).to(dtype)

        table = None
        if not rig.has_uniform_profile:
            cos_grid = np.linspace(0.0, 1.0, _PROFILE_SAMPLES)
            table = t(rig.profile_values(np.broadcast_to(cos_grid[:, None], (_PROFILE_SAMPLES,
                                                                              rig.num_leds))).T)
        return cls(t(rig.positions), t(rig.normals), t(rig.power), t(rig.camera.position), table)

    def select(self, leds: torch.Tensor | np.ndarray | slice) -> RigTensors:
        """The same rig restricted to some LEDs (in the given order)."""
        idx = leds if isinstance(leds, slice) else torch.as_tensor(leds, device=self.device)
        table = None if self.profile_table is None else self.profile_table[idx]
        return RigTensors(self.positions[idx], self.normals[idx], self.power[idx],
                          self.camera_position, table)


def _profile(rig: RigTensors, cos_l: torch.Tensor) -> torch.Tensor:
    """Ψ_l at cos θ_l (N, c) by linear interpolation in the per-LED table."""
    assert rig.profile_table is not None
    k = rig.profile_table.shape[1] - 1
    x = torch.clamp(cos_l, 0.0, 1.0) * k
    i0 = torch.clamp(torch.floor(x).long(), max=k - 1)
    w = x - i0.to(x.dtype)
    table = rig.profile_table.unsqueeze(0).expand(cos_l.shape[0], -1, -1)
    v0 = torch.gather(table, 2, i0.unsqueeze(-1)).squeeze(-1)
    v1 = torch.gather(table, 2, (i0 + 1).unsqueeze(-1)).squeeze(-1)
    return v0 + w * (v1 - v0)


@dataclass(frozen=True)
class _Shading:
    """Per point and LED, what Eq. 1 needs besides the BRDF, in the point's local frame."""

    led: torch.Tensor  # (N, c) E_l Ψ_l max(0, -n_l·ωi) / r²
    wi: torch.Tensor  # (N, 3, c) local light directions, components contiguous
    wo: torch.Tensor  # (N, 3) local view directions

    def view(self) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """ωo's components as (N, 1) columns, and 1 where the point faces the camera."""
        ox, oy, oz = (self.wo[:, k:k + 1] for k in range(3))
        return ox, oy, oz, (oz > 0).to(self.wo.dtype)


def _shading(rig: RigTensors, position: torch.Tensor, normal: torch.Tensor, tangent: torch.Tensor
             ) -> _Shading:
    frame = local_frame(normal, tangent)  # (N, 3, 3) rows t, b, n
    d = rig.positions.t().unsqueeze(0) - position.unsqueeze(-1)  # (N, 3, c)
    dx, dy, dz = d.unbind(1)
    r2 = dx * dx + dy * dy + dz * dz
    inv_r = torch.rsqrt(r2)
    nl = rig.normals
    cos_l = -(dx * nl[:, 0] + dy * nl[:, 1] + dz * nl[:, 2]) * inv_r
    led = rig.power * torch.clamp(cos_l, min=0) / r2
    if rig.profile_table is not None:
        led = led * _profile(rig, cos_l)
    wi = torch.bmm(frame, d) * inv_r.unsqueeze(1)
    v = rig.camera_position.unsqueeze(0) - position
    wo = to_local(frame, v / torch.linalg.vector_norm(v, dim=-1, keepdim=True))
    return _Shading(led, wi, wo)


def _diffuse(g: _Shading, seen: torch.Tensor) -> torch.Tensor:
    return g.led * torch.clamp(g.wi[:, 2], min=0) * (seen / math.pi)


def diffuse_terms(rig: RigTensors, position: torch.Tensor, normal: torch.Tensor, tangent: torch.Tensor
                  ) -> torch.Tensor:
    """The diffuse lumitexel per unit ρd (N, c), without the specular lobe's work."""
    g = _shading(rig, position, normal, tangent)
    return _diffuse(g, g.view()[3])


def _as_column(x: torch.Tensor | float, ref: torch.Tensor) -> torch.Tensor:
    t = torch.as_tensor(x, dtype=ref.dtype, device=ref.device)
    return t.reshape(-1, 1) if t.ndim else t


def lumitexel_terms(
    rig: RigTensors,
    position: torch.Tensor,
    normal: torch.Tensor,
    tangent: torch.Tensor,
    alpha_x: torch.Tensor,
    alpha_y: torch.Tensor,
) -> tuple[torch.Tensor, torch.Tensor]:
    """(diffuse, specular) lumitexels per unit ρd and ρs, each (N, c): m = ρd·Md + ρs·Ms.

    Eq. 1 with ``pipeline.physics.brdf``'s lobes (the tests check it against a per-LED float64
    reference built from them), arranged for speed, since this is the training stream's
    inner loop: components are contiguous (N, c) blocks, the cos θi of Eq. 1 cancels the
    BRDF's 1 / cos θi, the half vector is never normalised (with unit ωi, ωo:
    |ωi + ωo|² = 2 (1 + ωi·ωo) and ωi·h = sqrt((1 + ωi·ωo) / 2)), and masks are folded
    into factors that are zero anyway (where cos θi <= 0 the LED factor times
    max(0, cos θi) vanishes; ωi·n > 0 and ωo·n > 0 imply h·n > 0).
    """
    g = _shading(rig, position, normal, tangent)
    wx, wy, wz = g.wi.unbind(1)
    ox, oy, oz, seen = g.view()
    led_lit = g.led * (wz > 0).to(wz.dtype)
    diffuse = _diffuse(g, seen)

    ax = _as_column(alpha_x, position)
    ay = _as_column(alpha_y, position)
    ax2, ay2 = ax * ax, ay * ay
    cio = wx * ox + wy * oy + wz * oz  # ωi·ωo
    hx, hy, hz = wx + ox, wy + oy, wz + oz  # unnormalised half vector, |h|² = 2 (1 + ωi·ωo)
    # rigs keep LEDs and camera above the sample plane, so ωi·ωo > -1; the clamps only
    # keep the arithmetic finite for any input
    s = (hx * hx / ax2 + hy * hy / ay2 + hz * hz) / torch.clamp(2.0 * (1.0 + cio), min=_EPS)
    inv_s = 1.0 / torch.clamp(s, min=1e-6)  # D = 1 / (π αx αy s²); s >= 1 whenever α <= 1
    c1 = 1.0 - torch.sqrt(torch.clamp(0.5 * (1.0 + cio), 0.0, 1.0))  # 1 - ωi·h
    c2 = c1 * c1
    fresnel = F0 + (1.0 - F0) * (c1 * c2 * c2)
    a2i = (ax2 * (wx * wx) + ay2 * (wy * wy)) / torch.clamp(wz * wz, min=_EPS)
    g1i = 2.0 / (1.0 + torch.sqrt(1.0 + a2i))
    a2o = (ax2 * (ox * ox) + ay2 * (oy * oy)) / torch.clamp(oz * oz, min=_EPS)
    g1o = 2.0 / (1.0 + torch.sqrt(1.0 + a2o))
    per_point = seen * g1o / (4.0 * math.pi * ax * ay * torch.clamp(oz, min=_EPS))  # (N, 1)
    specular = led_lit * (inv_s * inv_s) * fresnel * g1i * per_point
    return diffuse, specular


def render_lumitexels(
    rig: RigTensors,
    position: torch.Tensor,
    normal: torch.Tensor,
    tangent: torch.Tensor,
    rho_d: torch.Tensor,
    rho_s: torch.Tensor,
    alpha_x: torch.Tensor,
    alpha_y: torch.Tensor,
    chunk_elements: int = DEFAULT_CHUNK_ELEMENTS,
) -> torch.Tensor:
    """Grey lumitexels (N, c) for N points; per-point parameters are (N,) tensors.

    Differentiable with respect to every input. Points are processed in chunks of at
    most ``chunk_elements // c`` so memory stays bounded for any N.
    """
    n = position.shape[0]
    step = max(1, chunk_elements // max(1, rig.num_leds))
    if n <= step:
        md, ms = lumitexel_terms(rig, position, normal, tangent, alpha_x, alpha_y)
        return _as_column(rho_d, position) * md + _as_column(rho_s, position) * ms
    parts = []
    for s in range(0, n, step):
        sl = slice(s, s + step)
        parts.append(render_lumitexels(rig, position[sl], normal[sl], tangent[sl], rho_d[sl],
                                       rho_s[sl], alpha_x[sl], alpha_y[sl], chunk_elements))
    return torch.cat(parts)


def iter_point_chunks(n: int, num_leds: int, chunk_elements: int = DEFAULT_CHUNK_ELEMENTS
                      ) -> Iterator[slice]:
    """Slices of at most ``chunk_elements // num_leds`` points covering range(n)."""
    step = max(1, chunk_elements // max(1, num_leds))
    for s in range(0, n, step):
        yield slice(s, min(n, s + step))
