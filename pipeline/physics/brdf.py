"""Anisotropic GGX BRDF (Eq. 2 of Kang et al. 2018), batched and differentiable in torch.

    f = rho_d / pi + rho_s * D(h) F(wi, h) G(wi, wo) / (4 (wi.n)(wo.n))

Directions are in the local frame (x = tangent t, y = bitangent b = n x t, z = normal n).
D is the anisotropic GGX distribution (Walter et al. 2007; Heitz 2014), G the separable
Smith masking-shadowing with the anisotropic Lambda, F Schlick with F0 = 0.04. Every
function broadcasts over leading dimensions and works in float32 and float64, CPU and CUDA.
"""

from __future__ import annotations

import math

import torch

F0 = 0.04
ALPHA_MIN = 0.006
ALPHA_MAX = 0.5
_EPS = 1e-12


def ggx_distribution(h: torch.Tensor, alpha_x: torch.Tensor, alpha_y: torch.Tensor) -> torch.Tensor:
    """D(h) for a local half vector h (..., 3); zero below the surface."""
    hx, hy, hz = h.unbind(-1)
    s = hx * hx / (alpha_x * alpha_x) + hy * hy / (alpha_y * alpha_y) + hz * hz
    d = 1.0 / (math.pi * alpha_x * alpha_y * (s * s) + _EPS)
    return d * (hz > 0)


def smith_lambda(w: torch.Tensor, alpha_x: torch.Tensor, alpha_y: torch.Tensor) -> torch.Tensor:
    """Anisotropic Smith Λ(w) = (-1 + sqrt(1 + (αx² wx² + αy² wy²) / wz²)) / 2."""
    wx, wy, wz = w.unbind(-1)
    wz2 = torch.clamp(wz * wz, min=_EPS)
    a2 = (alpha_x * alpha_x * (wx * wx) + alpha_y * alpha_y * (wy * wy)) / wz2
    # sqrt(1 + a2) - 1 written as a2 / (sqrt(1 + a2) + 1): no cancellation near normal incidence
    return 0.5 * a2 / (torch.sqrt(1.0 + a2) + 1.0)


def smith_g1(w: torch.Tensor, alpha_x: torch.Tensor, alpha_y: torch.Tensor) -> torch.Tensor:
    return 1.0 / (1.0 + smith_lambda(w, alpha_x, alpha_y))


def schlick_fresnel(cos_theta: torch.Tensor, f0: float = F0) -> torch.Tensor:
    c1 = 1.0 - torch.clamp(cos_theta, 0.0, 1.0)
    c2 = c1 * c1
    return f0 + (1.0 - f0) * (c1 * c2 * c2)


def dot3(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """a · b over the last axis of size 3 (component-wise: torch's reduction over a length-3
    axis is several times slower than three multiply-adds on small batches)."""
    return a[..., 0] * b[..., 0] + a[..., 1] * b[..., 1] + a[..., 2] * b[..., 2]


def specular_lobe(
    wi: torch.Tensor, wo: torch.Tensor, alpha_x: torch.Tensor, alpha_y: torch.Tensor
) -> torch.Tensor:
    """D F G / (4 (wi.n)(wo.n)) — the specular BRDF per unit rho_s; zero off the hemisphere."""
    cos_i = wi[..., 2]
    cos_o = wo[..., 2]
    h = wi + wo
    h = h * torch.rsqrt(torch.clamp(dot3(h, h), min=_EPS)).unsqueeze(-1)
    d = ggx_distribution(h, alpha_x, alpha_y)
    f = schlick_fresnel(dot3(wi, h))
    g = smith_g1(wi, alpha_x, alpha_y) * smith_g1(wo, alpha_x, alpha_y)
    denom = 4.0 * torch.clamp(cos_i, min=_EPS) * torch.clamp(cos_o, min=_EPS)
    spec = d * f * g / denom
    return spec * ((cos_i > 0) & (cos_o > 0))


def diffuse_lobe(wi: torch.Tensor, wo: torch.Tensor) -> torch.Tensor:
    """1 / pi on the upper hemisphere — the diffuse BRDF per unit rho_d."""
    visible = (wi[..., 2] > 0) & (wo[..., 2] > 0)
    return visible.to(wi.dtype) / math.pi


def ggx_brdf(
    wi: torch.Tensor,
    wo: torch.Tensor,
    rho_d: torch.Tensor,
    rho_s: torch.Tensor,
    alpha_x: torch.Tensor,
    alpha_y: torch.Tensor,
) -> torch.Tensor:
    """f(wi, wo) of Eq. 2 for local unit directions (..., 3); parameters broadcast to (...)."""
    return rho_d * diffuse_lobe(wi, wo) + rho_s * specular_lobe(wi, wo, alpha_x, alpha_y)


def local_frame(normal: torch.Tensor, tangent: torch.Tensor) -> torch.Tensor:
    """Rows (t, b, n) of the local frame, (..., 3, 3), with t re-orthogonalised against n."""
    n = normal / torch.linalg.vector_norm(normal, dim=-1, keepdim=True)
    t = tangent - torch.sum(tangent * n, dim=-1, keepdim=True) * n
    t = t / torch.clamp(torch.linalg.vector_norm(t, dim=-1, keepdim=True), min=_EPS)
    b = torch.linalg.cross(n, t, dim=-1)
    return torch.stack([t, b, n], dim=-2)


def to_local(frame: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
    """World direction(s) w (..., 3) into the local frame (..., 3, 3): (w.t, w.b, w.n)."""
    return torch.einsum("...ij,...j->...i", frame, w)
