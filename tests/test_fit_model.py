"""The fitter's model and its pieces agree with the renderer, with derivatives and with scipy."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from pipeline.bench.fit_baseline import PointProblem, start_vector
from pipeline.fit.model import evaluate, orthonormalise, point_geometry, rotate_frames
from pipeline.fit.nnls import nnls2
from pipeline.fit.start import frame_from
from pipeline.physics.lumitexel import RigTensors, render_lumitexels
from pipeline.physics.synthesis import sample_parameters


def _params(rig, n: int, seed: int = 0):
    return sample_parameters(n, rig.sample_region, torch.Generator().manual_seed(seed),
                             dtype=torch.float64)


@pytest.mark.parametrize("rig_name", ["mini", "kang2018-gt"])
def test_model_equals_renderer(rig_name: str, request: pytest.FixtureRequest) -> None:
    rig = request.getfixturevalue({"mini": "mini_rig", "kang2018-gt": "gt_rig"}[rig_name])
    rt = RigTensors.from_rig(rig, dtype=torch.float64)
    p = _params(rig, 64)
    geo = point_geometry(rt, p.position)
    terms = evaluate(geo, frame_from(p.normal, p.tangent), p.alpha_x, p.alpha_y)
    ours = p.rho_d[:, None] * terms.md + p.rho_s[:, None] * terms.ms
    ref = render_lumitexels(rt, p.position, p.normal, p.tangent, p.rho_d, p.rho_s, p.alpha_x, p.alpha_y)
    assert torch.allclose(ours, ref, rtol=1e-7, atol=1e-9 * float(ref.abs().max()))


def test_analytic_jacobian_matches_autograd(mini_rig) -> None:
    rt = RigTensors.from_rig(mini_rig, dtype=torch.float64)
    p = _params(mini_rig, 12, seed=3)
    geo = point_geometry(rt, p.position)
    frame = frame_from(p.normal, p.tangent)
    jac = evaluate(geo, frame, p.alpha_x, p.alpha_y, p.rho_d, p.rho_s).jac
    assert jac is not None

    def model(x: torch.Tensor) -> torch.Tensor:  # x (N, 5): ω, ln αx, ln αy
        f = rotate_frames(frame, x[:, :3])
        # the renderer itself, at the rotated frame: derivatives of the real physics
        return render_lumitexels(rt, p.position, f[:, 2], f[:, 0], p.rho_d, p.rho_s,
                                 p.alpha_x * torch.exp(x[:, 3]), p.alpha_y * torch.exp(x[:, 4]))

    x0 = torch.zeros(12, 5, dtype=torch.float64)
    for k in range(5):
        e = torch.zeros_like(x0)
        e[:, k] = 1.0
        _, jvp = torch.func.jvp(model, (x0,), (e,))
        scale = float(jvp.abs().max())
        assert torch.allclose(jac[:, k], jvp, atol=1e-6 * scale), k


def test_numpy_reference_model_matches(mini_rig) -> None:
    rt = RigTensors.from_rig(mini_rig, dtype=torch.float64)
    p = _params(mini_rig, 8, seed=5)
    geo = point_geometry(rt, p.position)
    ref = render_lumitexels(rt, p.position, p.normal, p.tangent, p.rho_d, p.rho_s, p.alpha_x, p.alpha_y)
    for i in range(8):
        prob = PointProblem(geo.wi[i].T.numpy(), geo.h[i].T.numpy(), geo.wo[i].numpy(),
                            geo.led_factor[i].numpy(), geo.fresnel[i].numpy(), ref[i].numpy())
        x = start_vector(p.normal[i].numpy(), p.tangent[i].numpy(), float(p.alpha_x[i]),
                         float(p.alpha_y[i]), float(p.rho_d[i]), float(p.rho_s[i]))
        np.testing.assert_allclose(prob.model(x), ref[i].numpy(), rtol=1e-6,
                                   atol=1e-9 * float(ref[i].abs().max()))


def test_rotation_keeps_frames_orthonormal() -> None:
    g = torch.Generator().manual_seed(1)
    n = torch.nn.functional.normalize(torch.randn(100, 3, generator=g, dtype=torch.float64), dim=-1)
    n[:, 2] = n[:, 2].abs()
    f = frame_from(n)
    omega = torch.randn(100, 3, generator=g, dtype=torch.float64)
    r = rotate_frames(f, omega)
    eye = torch.eye(3, dtype=torch.float64).expand(100, 3, 3)
    assert torch.allclose(torch.bmm(r, r.transpose(1, 2)), eye, atol=1e-12)
    assert torch.allclose(torch.linalg.det(r), torch.ones(100, dtype=torch.float64))
    # rotating about the normal leaves it alone and turns the tangent by the angle
    spin = torch.zeros(100, 3, dtype=torch.float64)
    spin[:, 2] = 0.3
    r2 = rotate_frames(f, spin)
    assert torch.allclose(r2[:, 2], f[:, 2], atol=1e-12)
    assert torch.allclose(torch.sum(r2[:, 0] * f[:, 0], -1), torch.full((100,), math.cos(0.3),
                                                                         dtype=torch.float64))
    assert torch.allclose(orthonormalise(r2), r2, atol=1e-12)


@settings(max_examples=60, deadline=None)
@given(st.integers(min_value=0, max_value=10_000))
def test_nnls2_matches_scipy(seed: int) -> None:
    from scipy.optimize import nnls

    rng = np.random.default_rng(seed)
    a = rng.normal(size=(12, 2))
    if seed % 3 == 0:
        a[:, 1] = a[:, 0] * 2.0 + 1e-9 * rng.normal(size=12)  # (nearly) collinear columns
    y = rng.normal(size=12)
    _ref, ref_res = nnls(a, y)
    t = torch.as_tensor
    x1, x2 = nnls2(t(a[:, 0] @ a[:, 0]), t(a[:, 0] @ a[:, 1]), t(a[:, 1] @ a[:, 1]), t(a[:, 0] @ y),
                   t(a[:, 1] @ y))
    ours = np.array([float(x1), float(x2)])
    assert ours.min() >= 0
    res = np.linalg.norm(a @ ours - y)
    assert res <= ref_res + 1e-6 * (1 + ref_res)
