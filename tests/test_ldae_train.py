"""L-DAE training (tiny runs), resume, PCA baseline, pattern export and evaluation."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from pipeline.errors import CancelledError, LumistageError
from pipeline.ldae.config import TrainConfig
from pipeline.ldae.modelio import load_model
from pipeline.ldae.train import build_net, resolve_device, train, validation_l_auto

TINY = [16, 16, 16, 16, 16, 16, 32, 32, 32, 32]




def tiny_config(**kw) -> TrainConfig:
    base = dict(rig="mini", num_patterns=4, steps=40, lr=1e-3, lr_final=1e-4, batch_size=20,
                hidden_widths=TINY, validation_size=100, mean_samples=200, pca_samples=600, bn_samples=100,
                report_every=10, validate_every=20, checkpoint_every=20, device="cpu")
    base.update(kw)
    return TrainConfig(**base)


def run_all(*args, **kw):
    return list(train(*args, **kw))


def test_training_lowers_validation_loss_and_writes_run(tmp_path, mini_rig):
    cfg = tiny_config(steps=60)
    from pipeline.physics.synthesis import fixed_set

    net0 = build_net(mini_rig, cfg, resolve_device("cpu"))
    val = fixed_set(mini_rig, cfg.validation_size, seed=cfg.validation_seed)
    before = validation_l_auto(net0, val, quantize=True)
    events = run_all(tmp_path / "run", cfg, rig=mini_rig)
    kinds = [e.kind for e in events]
    assert kinds.count("progress") == 6 and kinds.count("validation") == 3 and kinds[-1] == "done"
    vals = [e.l_auto for e in events if e.kind == "validation"]
    assert vals[-1] < before
    rows = [json.loads(line) for line in (tmp_path / "run" / "metrics.jsonl").read_text().splitlines()]
    assert {r["kind"] for r in rows} == {"train", "validation"}
    assert (tmp_path / "run" / "loss.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    model = load_model(tmp_path / "run" / "model", mini_rig)
    assert model.sidecar["metrics"]["val_l_auto_uint8"] == pytest.approx(min(
        e.extra["val_l_auto_uint8"] for e in events if e.kind == "validation"))
    assert model.sidecar["training"]["num_patterns"] == 4
    with pytest.raises(LumistageError, match="--resume"):
        run_all(tmp_path / "run", cfg, rig=mini_rig)


def test_cancel_leaves_checkpoint_and_resume_matches_uninterrupted(tmp_path, mini_rig):
    cfg = tiny_config(steps=40, quantize_in_loop=True, noise_in_loop=0.02)
    run_all(tmp_path / "a", cfg, rig=mini_rig)
    calls = {"n": 0}

    def cancel() -> bool:
        calls["n"] += 1
        return calls["n"] > 25  # stops after step 25, between checkpoints

    with pytest.raises(CancelledError):
        run_all(tmp_path / "b", cfg, rig=mini_rig, cancel=cancel)
    state = json.loads((tmp_path / "b" / "checkpoint" / "state.json").read_text())
    assert state["step"] == 25
    events = run_all(tmp_path / "b", cfg, resume=True, rig=mini_rig)
    assert events[0].step > 25 and events[-1].step == 40
    a = load_model(tmp_path / "a" / "model")
    b = load_model(tmp_path / "b" / "model")
    assert a.sidecar["step"] == b.sidecar["step"]
    for key, value in a.net.state_dict().items():
        assert torch.allclose(value.float(), b.net.state_dict()[key].float(), atol=1e-6), key


def test_pca_encoder_is_fixed_and_physical(tmp_path, mini_rig):
    cfg = tiny_config(encoder="pca", steps=20, validate_every=20)
    run_all(tmp_path / "pca", cfg, rig=mini_rig)
    model = load_model(tmp_path / "pca" / "model", mini_rig)
    p = model.patterns_float()
    assert model.kind == "pca"
    assert p.min() >= 0 and p.max() <= 1
    assert np.allclose(p * 255, np.round(p * 255), atol=1e-4)  # exactly 8-bit
    assert np.allclose(p.max(axis=1), 1.0) and np.allclose(p.min(axis=1), 0.0)
    net0 = build_net(mini_rig, cfg, resolve_device("cpu"))
    assert np.allclose(net0.patterns.detach().numpy(), p)  # training did not move them


@pytest.fixture(scope="module")
def tiny_models(tmp_path_factory, mini_rig):
    """A tiny learned and a tiny PCA model (20 steps each), shared by the tests below."""
    root = tmp_path_factory.mktemp("ldae")
    run_all(root / "r", tiny_config(steps=20), rig=mini_rig)
    run_all(root / "p", tiny_config(steps=20, encoder="pca"), rig=mini_rig)
    return root / "r" / "model", root / "p" / "model"


def test_patterns_export_and_eval(tmp_path, mini_rig, tiny_models):
    from pipeline.ldae.evaluate import evaluate
    from pipeline.ldae.patterns import export_patterns, read_patterns

    model = load_model(tiny_models[0], mini_rig)
    doc = export_patterns(model, mini_rig, tmp_path / "pat", samples=100)
    arr, side = read_patterns(tmp_path / "pat", mini_rig)
    assert arr.dtype == np.uint8 and arr.shape == (4, 640)
    assert np.array_equal(arr, model.patterns_uint8())
    assert len(list((tmp_path / "pat").glob("pattern_*.png"))) == 4
    assert side["encoded_mean"] == pytest.approx(list(model.encoded_mean()))
    assert set(doc["l_auto"]) >= {"float_patterns", "uint8_patterns"}
    baseline = load_model(tiny_models[1], mini_rig)
    ev = evaluate(model, mini_rig, baseline, samples=200, seed=5, kappas=(0.0, 0.05))
    assert set(ev["l_auto"]) == {"ldae", "ldae_pinv", "pca_pinv", "pca_decoder", "mean"}
    for row in ev["l_auto"].values():
        assert set(row) == {"float", "uint8", "noise"} and set(row["noise"]) == {"0", "0.05"}
        assert all(np.isfinite(v) and v >= 0 for v in [row["float"], row["uint8"], *row["noise"].values()])
    # Noise hurts the linear decoder; the noiseless entry equals the 8-bit one.
    assert ev["l_auto"]["ldae_pinv"]["noise"]["0.05"] > ev["l_auto"]["ldae_pinv"]["noise"]["0"]
    assert ev["l_auto"]["ldae"]["noise"]["0"] == pytest.approx(ev["l_auto"]["ldae"]["uint8"])


def test_rmsprop_update_rule():
    """torch's RMSprop(alpha, eps, momentum) rule, written out in numpy (torch.optim itself
    would import torch._dynamo, which is what the module avoids)."""
    from pipeline.ldae.optim import RmsProp

    rng = np.random.default_rng(4)
    w0 = rng.normal(size=(5, 3))
    grads = [rng.normal(size=(5, 3)) for _ in range(4)]
    a = torch.tensor(w0, dtype=torch.float64, requires_grad=True)
    opt = RmsProp([a], lr=1e-2, alpha=0.9, eps=1e-8, momentum=0.9)
    w, v, buf = w0.copy(), np.zeros_like(w0), np.zeros_like(w0)
    for g in grads:
        a.grad = torch.tensor(g)
        opt.step()
        v = 0.9 * v + 0.1 * g * g
        buf = 0.9 * buf + g / (np.sqrt(v) + 1e-8)
        w = w - 1e-2 * buf
    assert np.allclose(a.detach().numpy(), w, atol=1e-12)
    state = opt.state_dict()
    other = RmsProp([a], lr=5.0)
    other.load_state_dict(state)
    assert other.param_groups[0]["lr"] == 1e-2
    assert torch.equal(other.state[0]["square_avg"], opt.state[0]["square_avg"])


def test_cli_patterns_export_and_eval_json(tmp_path, tiny_models, capsys):
    from app.cli.main import main

    learned, pca = (str(p) for p in tiny_models)
    assert main(["patterns", "export", learned, "--out", str(tmp_path / "pat"), "--samples", "50"]) == 0
    assert len(list((tmp_path / "pat").glob("pattern_*.png"))) == 4
    capsys.readouterr()
    assert main(["eval", learned, "--baseline", pca, "--samples", "100", "--kappas", "0,0.1",
                 "--json", "--device-torch", "cpu"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["format"] == "lumistage-ldae-eval" and doc["samples"] == 100
    assert set(doc["l_auto"]) == {"ldae", "ldae_pinv", "pca_pinv", "pca_decoder", "mean"}
    assert main(["eval", learned, "--rig", "kang2018-gt", "--samples", "10"]) == 1
    assert "made for rig 'mini'" in capsys.readouterr().err
