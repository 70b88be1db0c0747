"""Anisotropic GGX: properties that a wrong formula would break."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from pipeline.physics.brdf import (
    F0,
    ggx_brdf,
    ggx_distribution,
    local_frame,
    schlick_fresnel,
    smith_g1,
    specular_lobe,
    to_local,
)

D64 = torch.float64


def _dir(theta: float, phi: float) -> torch.Tensor:
    return torch.tensor([math.sin(theta) * math.cos(phi), math.sin(theta) * math.sin(phi),
                         math.cos(theta)], dtype=D64)


@pytest.mark.parametrize(("ax", "ay"), [(0.5, 0.5), (0.3, 0.05), (0.006, 0.02), (0.5, 0.006)])
def test_projected_distribution_integrates_to_one(ax: float, ay: float) -> None:
    """∫ D(h) (h·n) dω_h = 1, by quadrature in the stretched slope plane.

    With slopes s = (αx u, αy v) and h ∝ (-s, 1), dω_h (h·n) = cos⁴θ ds; the radial grid is
    logarithmic so the narrowest lobes are resolved and the tail beyond R is added exactly
    for the GGX form (1 / (1 + R²)) — if D were wrong, the sum would not be 1.
    """
    r = np.concatenate([[0.0], np.geomspace(1e-4, 1e3, 4000)])
    phi = (np.arange(256) + 0.5) * 2 * np.pi / 256
    rm, pm = np.meshgrid(0.5 * (r[1:] + r[:-1]), phi, indexing="ij")
    dr = np.diff(r)[:, None]
    sx, sy = ax * rm * np.cos(pm), ay * rm * np.sin(pm)
    h = np.stack([-sx, -sy, np.ones_like(sx)], -1)
    h /= np.linalg.norm(h, axis=-1, keepdims=True)
    d = ggx_distribution(torch.tensor(h), torch.tensor(ax, dtype=D64), torch.tensor(ay, dtype=D64))
    integrand = d.numpy() * h[..., 2] ** 4 * ax * ay * rm  # Jacobian of (u, v) -> polar
    total = np.sum(integrand * dr * (2 * np.pi / 256)) + 1 / (1 + r[-1] ** 2)
    assert total == pytest.approx(1.0, abs=2e-3)


def test_projected_distribution_monte_carlo() -> None:
    """The same identity by plain Monte Carlo over the hemisphere (broad anisotropic lobe)."""
    gen = torch.Generator().manual_seed(3)
    n = 2_000_000
    z = torch.rand(n, generator=gen, dtype=D64)
    phi = 2 * math.pi * torch.rand(n, generator=gen, dtype=D64)
    s = torch.sqrt(1 - z * z)
    h = torch.stack([s * torch.cos(phi), s * torch.sin(phi), z], -1)
    d = ggx_distribution(h, torch.tensor(0.45, dtype=D64), torch.tensor(0.25, dtype=D64))
    estimate = float(torch.mean(d * z) * 2 * math.pi)
    assert estimate == pytest.approx(1.0, abs=0.01)


unit_angles = st.tuples(st.floats(0.0, 1.5), st.floats(0.0, 2 * math.pi))
alphas = st.floats(0.006, 0.5)


@settings(max_examples=200, deadline=None)
@given(unit_angles, unit_angles, alphas, alphas, st.floats(0, 1), st.floats(0, 1))
def test_reciprocity(a, b, ax, ay, rd, rs) -> None:
    wi, wo = _dir(*a), _dir(*b)
    args = [torch.tensor(v, dtype=D64) for v in (rd, rs, ax, ay)]
    f1 = ggx_brdf(wi, wo, *args)
    f2 = ggx_brdf(wo, wi, *args)
    assert float(f1) == pytest.approx(float(f2), rel=1e-9, abs=1e-12)
    assert float(f1) >= 0 and math.isfinite(float(f1))


@settings(max_examples=100, deadline=None)
@given(unit_angles, unit_angles, alphas, st.floats(0, 2 * math.pi))
def test_isotropic_case_is_rotation_invariant_and_matches_closed_form(a, b, alpha, rot) -> None:
    wi, wo = _dir(*a), _dir(*b)
    al = torch.tensor(alpha, dtype=D64)
    spec = specular_lobe(wi, wo, al, al)
    c, s = math.cos(rot), math.sin(rot)
    rz = torch.tensor([[c, -s, 0], [s, c, 0], [0, 0, 1]], dtype=D64)
    assert float(specular_lobe(rz @ wi, rz @ wo, al, al)) == pytest.approx(float(spec), rel=1e-9,
                                                                             abs=1e-12)
    # textbook isotropic GGX (Walter et al. 2007) written independently
    h = (wi + wo) / torch.linalg.vector_norm(wi + wo)
    cos_h, ci, co = float(h[2]), float(wi[2]), float(wo[2])
    d = alpha**2 / (math.pi * (cos_h**2 * (alpha**2 - 1) + 1) ** 2)

    def g1(cz: float) -> float:
        tan2 = (1 - cz * cz) / (cz * cz)
        return 2 / (1 + math.sqrt(1 + alpha**2 * tan2))

    f = F0 + (1 - F0) * (1 - float(wi @ h)) ** 5
    expect = d * f * g1(ci) * g1(co) / (4 * ci * co)
    assert float(spec) == pytest.approx(expect, rel=1e-7, abs=1e-12)


def test_anisotropy_axis_follows_the_tangent() -> None:
    """A lobe narrow along t and wide along b: moving wi along b keeps more energy."""
    ax, ay = torch.tensor(0.02, dtype=D64), torch.tensor(0.3, dtype=D64)
    wo = _dir(0.3, 0.0)
    mirror = torch.tensor([-wo[0], -wo[1], wo[2]])
    along_t = _dir(0.3 + 0.1, math.pi)
    along_b = (mirror + torch.tensor([0, 0.1, 0], dtype=D64))
    along_b = along_b / torch.linalg.vector_norm(along_b)
    assert specular_lobe(along_b, wo, ax, ay) > 20 * specular_lobe(along_t, wo, ax, ay)


def test_smith_and_fresnel_limits() -> None:
    al = torch.tensor(0.3, dtype=D64)
    normal = torch.tensor([0, 0, 1.0], dtype=D64)
    assert float(smith_g1(normal, al, al)) == pytest.approx(1.0)
    grazing = _dir(1.5607, 0.3)
    assert 0 < float(smith_g1(grazing, al, al)) < 0.3
    assert float(schlick_fresnel(torch.tensor(1.0))) == pytest.approx(F0)
    assert float(schlick_fresnel(torch.tensor(0.0))) == pytest.approx(1.0)


@pytest.mark.parametrize(("ax", "ay"), [(0.5, 0.5), (0.1, 0.4), (0.02, 0.02)])
@pytest.mark.parametrize("theta_o", [0.0, 0.7, 1.3])
def test_white_furnace_energy_bound(ax: float, ay: float, theta_o: float) -> None:
    """Directional albedo of the lobes: diffuse (ρd = 1) is exactly 1, specular never above 1."""
    gen = torch.Generator().manual_seed(1)
    n = 150_000
    u1 = torch.rand(n, generator=gen, dtype=D64)
    u2 = torch.rand(n, generator=gen, dtype=D64)
    # cosine-weighted sampling of wi: estimator f * pi
    r, phi = torch.sqrt(u1), 2 * math.pi * u2
    wi = torch.stack([r * torch.cos(phi), r * torch.sin(phi), torch.sqrt(1 - u1)], -1)
    wo = _dir(theta_o, 0.4).expand(n, 3)
    one, zero = torch.tensor(1.0, dtype=D64), torch.tensor(0.0, dtype=D64)
    a_x, a_y = torch.tensor(ax, dtype=D64), torch.tensor(ay, dtype=D64)
    diffuse = float(torch.mean(ggx_brdf(wi, wo, one, zero, a_x, a_y)) * math.pi)
    assert diffuse == pytest.approx(1.0, abs=1e-9)
    spec = float(torch.mean(ggx_brdf(wi, wo, zero, one, a_x, a_y)) * math.pi)
    assert 0 < spec <= 1.0


def test_local_frame_is_orthonormal_and_right_handed() -> None:
    n = torch.tensor([[0.3, -0.2, 0.9]], dtype=D64)
    t = torch.tensor([[1.0, 0.5, 0.0]], dtype=D64)
    frame = local_frame(n, t)[0]
    assert torch.allclose(frame @ frame.T, torch.eye(3, dtype=D64), atol=1e-12)
    assert float(torch.det(frame)) == pytest.approx(1.0)
    local_n = to_local(frame, n[0] / torch.linalg.vector_norm(n[0]))
    assert torch.allclose(local_n, torch.tensor([0, 0, 1.0], dtype=D64), atol=1e-12)


def test_below_horizon_is_zero_and_float32_matches_float64() -> None:
    below = _dir(2.0, 0.0)
    above = _dir(0.4, 1.0)
    args = [torch.tensor(v, dtype=D64) for v in (0.5, 0.5, 0.1, 0.2)]
    assert float(ggx_brdf(below, above, *args)) == 0.0
    assert float(ggx_brdf(above, below, *args)) == 0.0
    f64 = ggx_brdf(above, _dir(0.5, 4.0), *args)
    f32 = ggx_brdf(above.float(), _dir(0.5, 4.0).float(), *[a.float() for a in args])
    assert float(f32) == pytest.approx(float(f64), rel=1e-5)


def test_brdf_is_differentiable() -> None:
    wi = _dir(0.4, 0.2).requires_grad_(True)
    wo = _dir(0.3, 2.2)
    params = [torch.tensor(v, dtype=D64, requires_grad=True) for v in (0.3, 0.7, 0.12, 0.3)]
    assert torch.autograd.gradcheck(lambda a, b, c, d, e: ggx_brdf(a, wo, b, c, d, e),
                                    (wi, *params))
