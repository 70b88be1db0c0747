"""Decoder width presets, half-precision model storage and the CUDA autocast switch."""

from __future__ import annotations

import json

import pytest
import torch

from app.cli.main import main
from pipeline.ldae.config import TrainConfig
from pipeline.ldae.model import KANG2018_WIDTHS, WIDTH_PRESETS, LdaeArchitecture, LdaeNet, parse_widths
from pipeline.ldae.modelio import WEIGHTS, load_model, save_model, stored_state
from pipeline.ldae.train import training_autocast


def test_presets_parse_by_name_and_lists_still_work() -> None:
    assert parse_widths("paper") == KANG2018_WIDTHS
    assert parse_widths("Wide") == WIDTH_PRESETS["wide"]
    assert parse_widths("1,2,3,4,5,6,7,8,9,10") == tuple(range(1, 11))
    for bad in ("huge", "1,2,3", "1,2,3,4,5,6,7,8,9,0", "a,b"):
        with pytest.raises(ValueError):
            parse_widths(bad)
    for name, widths in WIDTH_PRESETS.items():
        assert len(widths) == 10, name


def test_train_command_names_a_bad_preset(capsys: pytest.CaptureFixture[str], tmp_path) -> None:
    assert main(["train", "--rig", "mini", "--out", str(tmp_path / "r"), "--widths", "huge"]) == 1
    assert "--widths" in capsys.readouterr().err


def _random_net(num_leds: int = 640, patterns: int = 4) -> LdaeNet:
    gen = torch.Generator().manual_seed(3)
    net = LdaeNet(LdaeArchitecture(num_leds, patterns, (8,) * 6 + (16,) * 4), torch.rand(num_leds), gen)
    with torch.no_grad():
        net.patterns.copy_(torch.rand(patterns, num_leds, generator=gen))
        for m in net.modules():
            if isinstance(m, torch.nn.BatchNorm1d):
                m.running_mean.uniform_(-0.5, 0.5, generator=gen)
                m.running_var.uniform_(0.5, 2.0, generator=gen)
    return net.eval()


def test_half_storage_keeps_patterns_and_statistics_exact(tmp_path, mini_rig) -> None:
    net = _random_net()
    full = save_model(tmp_path / "f32", net, mini_rig, training={}, step=1, metrics={})
    half = save_model(tmp_path / "f16", net, mini_rig, training={}, step=1, metrics={}, storage="float16")
    state = stored_state(net, "float16")
    halves = {k for k, v in state.items() if v.dtype == torch.float16}
    assert halves and all(k.startswith("decoder.") and k.endswith(".weight") for k in halves)
    a, b = load_model(full, mini_rig), load_model(half, mini_rig)
    assert json.loads((half / "model.json").read_text())["weights"]["storage"] == "float16"
    assert (half / WEIGHTS).stat().st_size < 0.75 * (full / WEIGHTS).stat().st_size
    assert (a.patterns_uint8() == b.patterns_uint8()).all()
    assert torch.equal(a.net.mean, b.net.mean)
    for p in b.net.parameters():
        assert p.dtype == torch.float32  # computation stays float32
    meas = a.measure(torch.rand(64, 640))
    da, db = a.decode(meas), b.decode(meas)
    assert torch.allclose(da, db, rtol=0, atol=2e-3 * float(da.abs().max()))
    assert not torch.equal(da, db)  # the weights really were stored in half precision


def test_storage_is_validated(mini_rig, tmp_path) -> None:
    from pipeline.errors import FileFormatError, LumistageError

    with pytest.raises(LumistageError, match="storage"):
        save_model(tmp_path / "m", _random_net(), mini_rig, training={}, step=0, metrics={}, storage="int4")
    with pytest.raises(FileFormatError, match="weights_storage"):
        TrainConfig(weights_storage="bfloat16").validate()


def test_autocast_only_on_cuda() -> None:
    import contextlib

    assert isinstance(training_autocast(torch.device("cpu"), True), contextlib.nullcontext)
    assert isinstance(training_autocast(torch.device("cuda"), False), contextlib.nullcontext)
    if torch.cuda.is_available():
        assert isinstance(training_autocast(torch.device("cuda"), True), torch.autocast)


@pytest.mark.gpu
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_mixed_precision_training_step_on_cuda(mini_rig) -> None:
    from pipeline.ldae.loss import total_loss
    from pipeline.physics.synthesis import LumitexelStream

    net = LdaeNet(LdaeArchitecture(640, 16)).cuda()
    _, x = LumitexelStream(mini_rig, 50, seed=0, device="cuda").next_batch()
    with training_autocast(torch.device("cuda"), True):
        decoded = net(x)
    assert decoded.dtype == torch.bfloat16
    loss, _ = total_loss(decoded.float(), x, net.patterns)
    loss.backward()
    assert all(p.grad is None or p.grad.dtype == torch.float32 for p in net.parameters())
