"""L-DAE model, loss and model files: shapes, nonnegativity, Eq. 5-7, mean subtraction, I/O."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch

from pipeline.errors import FileFormatError, LumistageError
from pipeline.ldae.loss import barrier, l_auto, safe_log1p, total_loss
from pipeline.ldae.model import (
    WIDTH_PRESETS,
    LdaeArchitecture,
    LdaeNet,
    default_hidden_widths,
    initial_patterns,
    quantize_ste,
    quantize_uint8,
    xavier_bound,
)
from pipeline.ldae.modelio import load_model, save_model

TINY = (8, 8, 8, 8, 8, 8, 8, 8, 8, 8)




def tiny_net(num_leds: int = 640, patterns: int = 4, mean: torch.Tensor | None = None) -> LdaeNet:
    return LdaeNet(LdaeArchitecture(num_leds, patterns, TINY), mean)


def test_architecture_shapes_and_layer_order():
    net = LdaeNet(LdaeArchitecture(640, 16))
    fcs = [m for m in net.decoder.net if isinstance(m, torch.nn.Linear)]
    bns = [m for m in net.decoder.net if isinstance(m, torch.nn.BatchNorm1d)]
    acts = [m for m in net.decoder.net if isinstance(m, torch.nn.LeakyReLU)]
    assert len(fcs) == 11 and len(bns) == 10 and len(acts) == 10
    assert [f.out_features for f in fcs] == [*default_hidden_widths(640), 640]
    assert fcs[0].in_features == 16
    # BN precedes every FC but the first; the first module is the first FC.
    assert isinstance(net.decoder.net[0], torch.nn.Linear)
    assert isinstance(net.decoder.net[-1], torch.nn.Linear)  # the last layer is linear
    widths = [f.out_features for f in fcs]
    assert widths[:-1] == sorted(widths[:-1])
    assert default_hidden_widths(10240) == WIDTH_PRESETS["tiny"]  # the sweep's choice (docs/ldae.md)
    x = torch.rand(5, 640)
    net.eval()
    assert net(x).shape == (5, 640)
    assert net.measure(x).shape == (5, 16)


def test_xavier_initialisation_bounds():
    net = LdaeNet(LdaeArchitecture(640, 16))
    for fc in (m for m in net.decoder.net if isinstance(m, torch.nn.Linear)):
        bound = xavier_bound(fc.in_features, fc.out_features)
        w = fc.weight.detach()
        assert float(w.abs().max()) <= bound + 1e-6
        assert float(w.abs().max()) > 0.8 * bound
        assert float(fc.bias.detach().abs().max()) == 0.0


def test_initial_patterns_are_folded_normal():
    w = initial_patterns(32, 640, torch.Generator().manual_seed(3))
    assert w.shape == (32, 640) and float(w.min()) >= 0.0 and float(w.max()) <= 1.0
    # |N(0, 0.01)| has mean 0.01 * sqrt(2 / pi).
    assert abs(float(w.mean()) - 0.01 * math.sqrt(2 / math.pi)) < 3e-4


def test_barrier_values():
    w = torch.tensor([-0.1, 0.0, 0.005, 0.5, 0.995, 1.0, 1.2])
    b = barrier(w)
    assert float(b[3]) == pytest.approx(0.0, abs=1e-6)
    # At w = ε (and 1 - ε) one tanh is 0 and the other -1: the barrier is 1.
    assert float(b[2]) == pytest.approx(1.0, abs=1e-6) and float(b[4]) == pytest.approx(1.0, abs=1e-6)
    assert float(b[0]) == pytest.approx(2.0, abs=1e-3) and float(b[6]) == pytest.approx(2.0, abs=1e-3)
    assert float(b[1]) == pytest.approx(math.tanh(1.0) + 2.0 + math.tanh(-199.0), abs=1e-6)
    assert float(b[5]) == pytest.approx(float(b[1]), abs=1e-6)  # symmetric about 1/2


def test_l_auto_known_values_and_total_loss():
    truth = torch.tensor([[0.0, 1.0, math.e - 1]])
    decoded = torch.tensor([[math.e - 1, 1.0, 0.0]])
    assert float(l_auto(decoded, truth)) == pytest.approx(2.0, rel=1e-6)  # (1)^2 + 0 + (1)^2
    p = torch.tensor([[0.5, 0.0]])
    loss, la = total_loss(decoded, truth, p, lam=0.03, epsilon=0.005)
    assert float(la) == pytest.approx(2.0, rel=1e-6)
    assert float(loss) == pytest.approx(2.0 + 0.03 * float(barrier(p).sum()), rel=1e-6)
    # Below zero the transform continues linearly, so the gradient never dies.
    x = torch.tensor([-3.0, -0.5, 0.0, 2.0], requires_grad=True)
    y = safe_log1p(x)
    assert torch.allclose(y, torch.tensor([-3.0, -0.5, 0.0, math.log(3.0)]))
    y.sum().backward()
    assert torch.allclose(x.grad, torch.tensor([1.0, 1.0, 1.0, 1 / 3]))


def test_mean_subtraction_equivalence(mini_rig):
    """Subtracting the encoded mean from the measurements == encoding m - mean (Sec. 7)."""
    gen = torch.Generator().manual_seed(1)
    mean = torch.rand(640, generator=gen)
    net = tiny_net(mean=mean).eval()
    m = torch.rand(7, 640, generator=gen) * 3
    code_hw = net.measure(m) - net.patterns @ mean  # acquisition
    code_net = (m - mean) @ net.patterns.t()  # training
    assert torch.allclose(code_hw, code_net, atol=1e-4)
    with torch.no_grad():
        direct = net.decoder(code_net) + mean
        assert torch.allclose(net(m), direct, atol=1e-5)


def test_quantization_straight_through():
    w = torch.tensor([[-0.2, 0.1, 0.50196, 1.3]], requires_grad=True)
    q = quantize_ste(w)
    assert torch.allclose(q, torch.tensor([[0.0, 26 / 255, 128 / 255, 1.0]]))
    q.sum().backward()
    assert torch.allclose(w.grad, torch.ones_like(w))
    assert quantize_uint8(w).tolist() == [[0, 26, 128, 255]]


def test_save_load_round_trip_and_decode(tmp_path, mini_rig):
    mean = torch.rand(640, generator=torch.Generator().manual_seed(2))
    net = tiny_net(mean=mean).eval()
    with torch.no_grad():
        net.patterns.uniform_(0, 1)
    save_model(tmp_path / "m", net, mini_rig, training={"note": "test"}, step=7,
               metrics={"val_l_auto": 1.5})
    model = load_model(tmp_path / "m", mini_rig)
    assert (model.rig_name, model.num_patterns, model.num_leds) == ("mini", 4, 640)
    assert model.rig_hash == mini_rig.hash and len(model.sha256) == 64
    p8 = model.patterns_uint8()
    assert p8.dtype == np.uint8 and p8.shape == (4, 640)
    assert np.array_equal(p8, quantize_uint8(net.patterns).numpy())
    m = torch.rand(3, 640)
    b = m @ torch.as_tensor(p8).float().t() / 255.0
    out = model.decode(b)
    with torch.no_grad():
        expect = (net.decoder(b - (torch.as_tensor(p8).float() / 255) @ mean) + mean).clamp(min=0)
    assert out.shape == (3, 640) and torch.allclose(out, expect, atol=1e-5)
    assert float(out.min()) >= 0 and not out.requires_grad
    doc = json.loads((tmp_path / "m" / "model.json").read_text())
    assert doc["format"] == "lumistage-ldae-model" and doc["step"] == 7
    assert len(doc["mean_lumitexel"]) == 640 and doc["widths"][-1] == 640


def test_wrong_rig_and_damaged_files_are_refused(tmp_path, mini_rig, gt_rig):
    net = tiny_net()
    save_model(tmp_path / "m", net, mini_rig, training={}, step=0, metrics={})
    with pytest.raises(LumistageError, match="made for rig 'mini'"):
        load_model(tmp_path / "m", gt_rig)
    weights = tmp_path / "m" / "weights.safetensors"
    weights.write_bytes(weights.read_bytes()[:-10] + b"0123456789")
    with pytest.raises(FileFormatError, match=r"weights\.sha256"):
        load_model(tmp_path / "m")
    (tmp_path / "m" / "model.json").write_text('{"format": "something-else"}')
    with pytest.raises(FileFormatError, match="format"):
        load_model(tmp_path / "m")
    with pytest.raises(LumistageError, match="no model named"):
        load_model("no-such-model")


def test_shipped_models_load(mini_rig):
    from pipeline.resources import resource_path

    for name in ("mini-16", "mini-16-pca"):
        if not (resource_path("models", name) / "model.json").exists():
            pytest.skip(f"{name} not shipped yet")
        model = load_model(name, mini_rig)
        assert model.num_patterns == 16 and model.num_leds == 640
        assert model.patterns_uint8().shape == (16, 640)
