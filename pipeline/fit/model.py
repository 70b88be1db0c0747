"""The lumitexel model of the fitter: the renderer's physics with an analytic Jacobian.

For one point the quantities that do not depend on the BRDF parameters are computed once
(:class:`PointGeometry`): light directions ωi and half vectors h per LED (world), the LED
factor ``E_l Ψ_l max(0, -n_l·ωi) / r²`` and the Fresnel term (which depends on ωi·h only).
The parameters then enter only through the local frame (t, b, n) and αx, αy:

    m_l = Fl · [ρd/π · max(0, ωi·n) + ρs · D(h) F G1(ωi) G1(ωo) / (4 ωo·n)]

which equals ``pipeline.physics.lumitexel.render_lumitexels`` (the cos θi of Eq. 1 cancels the
one in the BRDF's denominator). The frame is updated by small rotations δω in its own
axes (no pole, no singular parameterisation); the derivative of a fixed vector's local
coordinates v is then ``∂v/∂ω_k = v × e_k``, which makes the Jacobian a few elementwise
products. Arrays are laid out (N, 3, c) so local coordinates are one batched matmul.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch

from pipeline.fit import kernels
from pipeline.physics.brdf import F0
from pipeline.physics.lumitexel import RigTensors, _profile

_EPS = 1e-12
NUM_PARAMS = 7  # ω_t, ω_b, ω_n, ln αx, ln αy, ρd, ρs


@dataclass
class PointGeometry:
    """Parameter-independent geometry of N points against a rig's c LEDs."""

    wi: torch.Tensor  # (N, 3, c) world light directions
    h: torch.Tensor  # (N, 3, c) world half vectors
    wo: torch.Tensor  # (N, 3) world view directions
    led_factor: torch.Tensor  # (N, c) E Ψ max(0, cos θ_l) / r², times the sample weight
    fresnel: torch.Tensor  # (N, c) Schlick F(ωi·h)
    spec_factor: torch.Tensor  # (N, c) led_factor · fresnel

    def __len__(self) -> int:
        return int(self.wo.shape[0])

    def select(self, idx: torch.Tensor) -> PointGeometry:
        return PointGeometry(self.wi[idx], self.h[idx], self.wo[idx], self.led_factor[idx],
                             self.fresnel[idx], self.spec_factor[idx])

    def part(self, sl: slice) -> PointGeometry:
        """A contiguous range of the points, as views (no copy)."""
        return PointGeometry(self.wi[sl], self.h[sl], self.wo[sl], self.led_factor[sl], self.fresnel[sl],
                             self.spec_factor[sl])

    def kernel_arrays(self) -> tuple[np.ndarray, ...]:
        """(wi, h, wo, led_factor, spec_factor) as the fused kernels take them (CPU numpy views)."""
        return tuple(a.contiguous().numpy() for a in (self.wi, self.h, self.wo, self.led_factor,
                                                      self.spec_factor))

    def leds(self, idx: torch.Tensor) -> PointGeometry:
        """The same points against a subset of the LEDs."""
        return PointGeometry(self.wi[:, :, idx].contiguous(), self.h[:, :, idx].contiguous(), self.wo,
                             self.led_factor[:, idx].contiguous(), self.fresnel[:, idx].contiguous(),
                             self.spec_factor[:, idx].contiguous())


def point_geometry(rig: RigTensors, position: torch.Tensor, weight: torch.Tensor | None = None
                   ) -> PointGeometry:
    """Geometry for points (N, 3); ``weight`` (N, c) in {0, 1} drops entries (saturated, NaN)."""
    if position.device.type == "cpu" and kernels.available():
        return _fused_point_geometry(rig, position, weight)
    d = rig.positions.unsqueeze(0) - position.unsqueeze(1)  # (N, c, 3)
    r2 = torch.sum(d * d, dim=-1)
    wi = d * torch.rsqrt(r2).unsqueeze(-1)
    v = rig.camera_position.unsqueeze(0) - position
    wo = v / torch.linalg.vector_norm(v, dim=-1, keepdim=True)
    h = wi + wo.unsqueeze(1)
    h = h / torch.clamp(torch.linalg.vector_norm(h, dim=-1, keepdim=True), min=_EPS)
    cos_l = -torch.sum(wi * rig.normals.unsqueeze(0), dim=-1)
    factor = rig.power.unsqueeze(0) * torch.clamp(cos_l, min=0) / r2
    if rig.profile_table is not None:
        factor = factor * _profile(rig, cos_l)
    if weight is not None:
        factor = factor * weight
    c = torch.clamp(torch.sum(wi * h, dim=-1), 0.0, 1.0)
    fresnel = F0 + (1.0 - F0) * (1.0 - c) ** 5
    return PointGeometry(wi.transpose(1, 2).contiguous(), h.transpose(1, 2).contiguous(), wo,
                         factor, fresnel, factor * fresnel)


def _fused_point_geometry(rig: RigTensors, position: torch.Tensor, weight: torch.Tensor | None
                          ) -> PointGeometry:
    """point_geometry by the fused kernel: one pass, no (N, c, 3) temporaries."""
    n, c, dt = int(position.shape[0]), rig.num_leds, rig.dtype
    wi, h = torch.empty(n, 3, c, dtype=dt), torch.empty(n, 3, c, dtype=dt)
    wo = torch.empty(n, 3, dtype=dt)
    factor, fresnel, spec = (torch.empty(n, c, dtype=dt) for _ in range(3))
    empty = np.zeros((0, 0), dtype=np.float64)
    table = empty if rig.profile_table is None else rig.profile_table.contiguous().numpy()
    w = empty if weight is None else weight.to(dt).contiguous().numpy()
    pos = position.to(dt).contiguous().numpy()
    # LED positions and normals as rows x, y, z: the kernel's vector loop reads them contiguous
    leds = [t.contiguous().numpy() for t in (rig.positions.t(), rig.normals.t(), rig.power,
                                             rig.camera_position)]
    outs = [t.numpy() for t in (wi, h, wo, factor, fresnel, spec)]

    def run(sl: slice) -> None:
        kernels.point_geometry_kernel(pos[sl], *leds[:3], table, leds[3], w[sl] if w.shape[0] else w, F0,
                                      *(o[sl] for o in outs))

    kernels.parallel_points(run, n, torch.get_num_threads())
    return PointGeometry(wi, h, wo, factor, fresnel, spec)


@dataclass
class Terms:
    """Diffuse and specular bases per unit albedo (N, c), and what the Jacobian needs."""

    md: torch.Tensor
    ms: torch.Tensor
    jac: torch.Tensor | None = None  # (N, 7, c): ∂(ρd Md + ρs Ms)/∂(ω, ln α, ρd, ρs) at given ρ


def _smith_g1(a2: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """G1 = 1 / (1 + Λ) = 2 / (1 + sqrt(1 + a²)) and ∂ln G1/∂a²."""
    sq = torch.sqrt(1.0 + a2)
    return 2.0 / (1.0 + sq), -0.5 / (sq * (1.0 + sq))


def evaluate(geo: PointGeometry, frame: torch.Tensor, alpha_x: torch.Tensor, alpha_y: torch.Tensor,
             rho_d: torch.Tensor | None = None, rho_s: torch.Tensor | None = None) -> Terms:
    """Md, Ms for frames (N, 3, 3) (rows t, b, n) and roughness (N,); with ρ, also the Jacobian."""
    hl = torch.bmm(frame, geo.h)  # (N, 3, c)
    wl = torch.bmm(frame, geo.wi)
    wol = torch.bmm(frame, geo.wo.unsqueeze(-1)).squeeze(-1)  # (N, 3)
    hx, hy, hz = hl.unbind(1)
    wx, wy, wz = wl.unbind(1)
    cos_o = wol[:, 2]
    vis_o = (cos_o > 0).to(frame.dtype)  # (N,)
    ax2 = (alpha_x * alpha_x).unsqueeze(-1)
    ay2 = (alpha_y * alpha_y).unsqueeze(-1)
    inv_ax2, inv_ay2 = 1.0 / ax2, 1.0 / ay2

    # ωi·n > 0 and ωo·n > 0 imply h·n > 0, so one mask covers D's support as well
    lit = (wz > 0).to(frame.dtype)
    md = geo.led_factor * torch.clamp(wz, min=0) * (vis_o * (1.0 / math.pi)).unsqueeze(-1)

    s = hx * hx * inv_ax2 + hy * hy * inv_ay2 + hz * hz
    inv_s = 1.0 / s
    # below the horizon the lobe is masked out; the clamp only keeps the arithmetic finite
    wz_c = torch.clamp(wz, min=1e-6)
    inv_wz2 = 1.0 / (wz_c * wz_c)
    a2i = (ax2 * wx * wx + ay2 * wy * wy) * inv_wz2
    sqi = torch.sqrt(1.0 + a2i)
    g1i = 2.0 / (1.0 + sqi)
    woz2 = torch.clamp(cos_o * cos_o, min=_EPS)
    a2o = (ax2.squeeze(-1) * wol[:, 0] ** 2 + ay2.squeeze(-1) * wol[:, 1] ** 2) / woz2
    g1o, kgo = _smith_g1(a2o)
    # per point: G1(ωo) / (4 cos θo) and D's 1 / (π αx αy)
    point = vis_o * g1o / (4.0 * torch.clamp(cos_o, min=_EPS) * math.pi * alpha_x * alpha_y)
    ms = geo.spec_factor * lit * g1i * (inv_s * inv_s) * point.unsqueeze(-1)
    if rho_d is None or rho_s is None:
        return Terms(md, ms)

    # ∂ln(spec)/∂ω_k: from D through h, from G1(ωi) through ωi, from G1(ωo)/cos_o (per point)
    u = 4.0 * inv_s
    gi = -1.0 / (sqi * (1.0 + sqi))  # 2 ∂ln G1/∂a²
    gw = gi / wz_c
    dls_x = u * hy * hz * (1.0 - inv_ay2) + gw * wy * (ay2 + a2i)
    dls_y = u * hx * hz * (inv_ax2 - 1.0) - gw * wx * (ax2 + a2i)
    dls_z = u * hx * hy * (inv_ay2 - inv_ax2) + gi * wx * wy * (ax2 - ay2) * inv_wz2
    ox, oy, oz = wol.unbind(-1)
    oz_safe = torch.where(oz > 0, oz, torch.ones_like(oz))
    ax2p, ay2p = ax2.squeeze(-1), ay2.squeeze(-1)
    go = 2.0 * kgo
    # ln(G1o / cos_o): ∂/∂ω_x uses (0, oz, -oy), ∂/∂ω_y uses (-oz, 0, ox), ∂/∂ω_z (oy, -ox, 0)
    dpo_x = go * oy / oz_safe * (ay2p + a2o) + oy / oz_safe
    dpo_y = -go * ox / oz_safe * (ax2p + a2o) - ox / oz_safe
    dpo_z = go * ox * oy * (ax2p - ay2p) / woz2
    giw = gi * inv_wz2
    dls_ax = u * hx * hx * inv_ax2 + giw * ax2 * wx * wx + (go * ax2p * ox * ox / woz2 - 1.0).unsqueeze(-1)
    dls_ay = u * hy * hy * inv_ay2 + giw * ay2 * wy * wy + (go * ay2p * oy * oy / woz2 - 1.0).unsqueeze(-1)
    spec = ms * rho_s.unsqueeze(-1)
    diff = geo.led_factor * lit * (vis_o * rho_d / math.pi).unsqueeze(-1)
    jac = torch.empty(md.shape[0], NUM_PARAMS, md.shape[1], dtype=md.dtype, device=md.device)
    jac[:, 0] = spec * (dls_x + dpo_x.unsqueeze(-1)) - diff * wy
    jac[:, 1] = spec * (dls_y + dpo_y.unsqueeze(-1)) + diff * wx
    jac[:, 2] = spec * (dls_z + dpo_z.unsqueeze(-1))
    jac[:, 3] = spec * dls_ax
    jac[:, 4] = spec * dls_ay
    jac[:, 5] = md
    jac[:, 6] = ms
    return Terms(md, ms, jac)


def rotate_frames(frame: torch.Tensor, omega: torch.Tensor) -> torch.Tensor:
    """Frames (N, 3, 3) turned by the rotation vectors ω (N, 3) given in their own axes."""
    # Rodrigues, Q = I + sinc θ [ω]x + (1 - cos θ)/θ² [ω]x², smooth (and differentiable) at ω = 0
    theta2 = torch.sum(omega * omega, dim=-1)
    theta = torch.sqrt(torch.clamp(theta2, min=_EPS))
    small = theta2 < 1e-8
    a = torch.where(small, 1.0 - theta2 / 6.0, torch.sin(theta) / theta)
    b = torch.where(small, 0.5 - theta2 / 24.0, (1.0 - torch.cos(theta)) / torch.clamp(theta2, min=_EPS))
    wx, wy, wz = omega.unbind(-1)
    zero = torch.zeros_like(wx)
    kmat = torch.stack([torch.stack([zero, -wz, wy], -1), torch.stack([wz, zero, -wx], -1),
                        torch.stack([-wy, wx, zero], -1)], dim=-2)
    eye = torch.eye(3, dtype=frame.dtype, device=frame.device).expand_as(kmat)
    q = eye + a.view(-1, 1, 1) * kmat + b.view(-1, 1, 1) * torch.bmm(kmat, kmat)
    new = torch.bmm(q.transpose(1, 2), frame)
    return orthonormalise(new)


def orthonormalise(frame: torch.Tensor) -> torch.Tensor:
    """Re-orthonormalise rows (t, b, n), keeping n and the plane of t."""
    n = frame[:, 2] / torch.linalg.vector_norm(frame[:, 2], dim=-1, keepdim=True)
    t = frame[:, 0] - torch.sum(frame[:, 0] * n, dim=-1, keepdim=True) * n
    t = t / torch.clamp(torch.linalg.vector_norm(t, dim=-1, keepdim=True), min=_EPS)
    b = torch.linalg.cross(n, t, dim=-1)
    return torch.stack([t, b, n], dim=1)
