"""Issue 20, device side: a controller whose replies cannot fit a frame, or that advertises a
payload limit no request fits, is refused up front with a clear error (docs/protocol.md)."""

from __future__ import annotations

import re
import signal

import pytest

from app.cli.main import main
from pipeline.device import LedControllerClient, VirtualLedController, serve_controller
from pipeline.device import protocol as p
from pipeline.errors import DeviceError, LumistageError

# STATUS's ACK: echoed command byte, shown slot u16, LEDs on u32, errors u32, slots u16, bitmap
MOST_SLOTS = (4096 - 1 - 12) * 8  # 32,664: the most whose STATUS reply fits a 4096-byte payload


def _serve_advertising(**info: int):
    """A virtual controller that works but whose INFO advertises ``info`` (slots, max_payload)."""
    controller = VirtualLedController(16)
    for name, value in info.items():
        setattr(controller, name, value)
    return serve_controller(controller)


@pytest.mark.parametrize("max_payload", [0, 5, 4097])
def test_a_device_advertising_an_unusable_max_payload_is_refused_at_connect(max_payload):
    with _serve_advertising(max_payload=max_payload) as handle, pytest.raises(DeviceError) as refused:
        LedControllerClient.open(handle.url, timeout=0.5, retries=1)
    assert re.search(rf"{handle.url}.*max_payload {max_payload}\b.*7\.\.4096", str(refused.value))


def test_a_device_whose_status_reply_cannot_fit_a_frame_is_refused_at_connect():
    with _serve_advertising(slots=MOST_SLOTS + 1) as handle, pytest.raises(DeviceError) as refused:
        LedControllerClient.open(handle.url, timeout=0.5, retries=1)
    assert re.search(rf"{handle.url}.*{MOST_SLOTS + 1} slots.*at most {MOST_SLOTS}", str(refused.value))


def test_the_virtual_controller_refuses_more_slots_than_a_status_reply_can_report():
    with pytest.raises(LumistageError, match=rf"{MOST_SLOTS + 1} slots.*at most {MOST_SLOTS}"):
        VirtualLedController(16, slots=MOST_SLOTS + 1)
    with pytest.raises(LumistageError, match="max_payload"):
        VirtualLedController(16, max_payload=5)
    device = VirtualLedController(16, slots=MOST_SLOTS)
    reply = p.FrameParser().feed(device.receive(p.encode_frame(1, p.Command.STATUS)))
    assert len(reply) == 1 and isinstance(reply[0], p.Frame) and len(reply[0].payload) == p.MAX_PAYLOAD


def test_virtual_rig_serve_refuses_slots_whose_status_reply_cannot_fit(monkeypatch, capsys):
    import pipeline.device

    def never(*args, **kwargs):
        raise AssertionError("the controller must not start with this many slots")

    monkeypatch.setattr(pipeline.device, "start_virtual_controller", never)
    monkeypatch.setattr(signal, "signal", lambda *args: None)  # run_serve must not touch pytest's handlers
    assert main(["virtual-rig", "serve", "--rig", "mini", "--slots", str(MOST_SLOTS + 1)]) == 1
    err = capsys.readouterr().err.strip()
    assert err == (f"lumistage: error: --slots: {MOST_SLOTS + 1} is not in 1..{MOST_SLOTS} "
                   "(a STATUS reply must fit one frame)")
