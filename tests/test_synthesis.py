"""Training-sample synthesis: the distributions of Sec. 5.2 and a reproducible stream."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from pipeline.physics.brdf import ALPHA_MAX, ALPHA_MIN
from pipeline.physics.synthesis import LumitexelStream, fixed_set, sample_from_maps, sample_parameters


def test_distributions(mini_rig) -> None:
    gen = torch.Generator().manual_seed(0)
    p = sample_parameters(50_000, mini_rig.sample_region, gen, dtype=torch.float64)
    n, t = p.normal.numpy(), p.tangent.numpy()
    assert np.allclose(np.linalg.norm(n, axis=1), 1) and np.allclose(np.linalg.norm(t, axis=1), 1)
    assert np.all(n[:, 2] >= 0)
    assert np.abs(np.sum(n * t, axis=1)).max() < 1e-9
    # uniform in solid angle: cos θ is uniform on [0, 1], azimuth uniform
    assert np.mean(n[:, 2]) == pytest.approx(0.5, abs=0.01)
    assert np.mean(n[:, 2] ** 2) == pytest.approx(1 / 3, abs=0.01)
    assert np.mean(np.arctan2(n[:, 1], n[:, 0]) > 0) == pytest.approx(0.5, abs=0.01)
    # tangent angle uniform in the tangent plane: no preferred axis on average
    assert np.abs(np.mean(t[:, 0] * t[:, 1])) < 0.01
    pos = p.position.numpy()
    assert np.all(np.abs(pos[:, :2]) <= 60) and np.all(pos[:, 2] == 0)
    assert np.std(pos[:, 0]) == pytest.approx(120 / math.sqrt(12), rel=0.02)
    for rho in (p.rho_d, p.rho_s):
        assert rho.min() >= 0 and rho.max() <= 1 and float(rho.mean()) == pytest.approx(0.5, abs=0.01)
    for alpha in (p.alpha_x, p.alpha_y):
        la = torch.log(alpha).numpy()
        assert alpha.min() >= ALPHA_MIN and alpha.max() <= ALPHA_MAX
        mid = (math.log(ALPHA_MIN) + math.log(ALPHA_MAX)) / 2
        assert np.mean(la) == pytest.approx(mid, abs=0.03)
    assert not torch.allclose(p.alpha_x, p.alpha_y)


def test_isotropic_variant(mini_rig) -> None:
    gen = torch.Generator().manual_seed(1)
    p = sample_parameters(100, mini_rig.sample_region, gen, isotropic=True)
    assert torch.equal(p.alpha_x, p.alpha_y)


def test_stream_is_seeded_and_reproducible(mini_rig) -> None:
    a = LumitexelStream(mini_rig, 32, seed=5)
    b = LumitexelStream(mini_rig, 32, seed=5)
    c = LumitexelStream(mini_rig, 32, seed=6)
    pa, ma = a.next_batch()
    pb, mb = b.next_batch()
    _, mc = c.next_batch()
    assert torch.equal(ma, mb) and torch.equal(pa.normal, pb.normal)
    assert not torch.equal(ma, mc)
    assert ma.shape == (32, 640) and ma.dtype == torch.float32
    assert torch.isfinite(ma).all() and (ma >= 0).all()
    # consecutive batches differ; the rendered batch equals rendering its parameters
    _, ma2 = a.next_batch()
    assert not torch.equal(ma, ma2)
    assert torch.allclose(pa.render(a.tensors), ma)


def test_fixed_set_is_deterministic(mini_rig) -> None:
    v1 = fixed_set(mini_rig, 300, seed=9, batch=128)
    v2 = fixed_set(mini_rig, 300, seed=9, batch=128)
    assert v1.shape == (300, 640) and torch.equal(v1, v2)


def test_parameters_drawn_from_maps(mini_rig) -> None:
    h, w = 4, 5
    rng = np.random.default_rng(0)
    normal = np.zeros((h, w, 3))
    normal[..., 2] = 1
    tangent = np.zeros((h, w, 3))
    tangent[..., 0] = 1
    maps = {"normal": normal, "tangent": tangent, "rho_d": rng.uniform(0, 1, (h, w, 3)),
            "rho_s": rng.uniform(0, 1, (h, w)), "alpha_x": np.full((h, w), 0.1),
            "alpha_y": np.full((h, w), 0.3)}
    gen = torch.Generator().manual_seed(2)
    p = sample_from_maps(maps, 500, mini_rig.sample_region, gen)
    grey = set(np.round(maps["rho_d"].mean(-1).ravel(), 5))
    assert set(np.round(p.rho_d.numpy().astype(float), 5)) <= grey
    assert torch.allclose(p.alpha_x, torch.tensor(0.1)) and torch.allclose(p.alpha_y, torch.tensor(0.3))
    stream = LumitexelStream(mini_rig, 16, seed=0, distribution="maps", maps=maps)
    _, m = stream.next_batch()
    assert m.shape == (16, 640)
    with pytest.raises(ValueError, match="needs SVBRDF maps"):
        LumitexelStream(mini_rig, 16, distribution="maps")
