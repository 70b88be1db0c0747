"""The client against the virtual controller over a real pty and a real loopback socket."""

from __future__ import annotations

import re
import socket
import threading
import time
import zlib

import numpy as np
import pytest
import serial

from pipeline.device import (
    LedControllerClient,
    VirtualLedController,
    serve_controller,
    start_virtual_controller,
)
from pipeline.device import protocol as p
from pipeline.errors import DeviceError, LumistageError


@pytest.fixture(params=["pty", "tcp"])
def rig_device(request, mini_rig):
    handle = start_virtual_controller(mini_rig, port=None if request.param == "pty" else 0)
    client = LedControllerClient.open(handle.url, timeout=0.3, retries=3)
    yield handle, client
    client.close()
    handle.stop()


def patterns(n: int, c: int, seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 256, (n, c), dtype=np.uint8)


def test_url_kinds(rig_device):
    handle, _ = rig_device
    assert handle.url.startswith(("/dev/pts/", "socket://127.0.0.1:"))


def test_every_command_end_to_end(rig_device, mini_rig):
    handle, client = rig_device
    c = mini_rig.num_leds
    info = client.info()
    assert (info.protocol_version, info.num_leds, info.slots) == (1, c, 64)
    assert "mini" in info.firmware
    assert client.status().uploaded_slots == []

    pats = patterns(3, c)
    for k, pat in enumerate(pats):
        client.upload_pattern(k, pat)
    assert client.checksum(1) == zlib.crc32(pats[1].tobytes())
    client.show(2)
    np.testing.assert_array_equal(handle.controller.led_state(), pats[2] / 255.0)
    status = client.status()
    assert status.shown_slot == 2 and status.uploaded_slots == [0, 1, 2]
    assert status.leds_on == np.count_nonzero(pats[2]) and status.error_count == 0

    client.set_leds([7], [255])  # one light at a time: everything else goes off
    state = handle.controller.led_state()
    assert state[7] == 1.0 and np.count_nonzero(state) == 1
    assert client.status().shown_slot is None

    client.set_leds([3, 600], [128, 1])
    state = handle.controller.led_state()
    assert np.flatnonzero(state).tolist() == [3, 600] and state[3] == 128 / 255

    client.all_off()
    assert not handle.controller.led_state().any() and client.status().leds_on == 0


def test_upload_and_verify_reports_progress(rig_device, mini_rig):
    handle, client = rig_device
    pats = patterns(16, mini_rig.num_leds, seed=1)
    seen = []
    client.upload_and_verify(pats, progress=lambda done, total: seen.append((done, total)))
    assert seen == [(k, 32) for k in range(1, 33)]
    for k in range(16):
        assert handle.controller.slot_bytes(k) == pats[k].tobytes()


def test_upload_and_verify_detects_a_corrupted_slot(rig_device, mini_rig):
    handle, client = rig_device
    handle.controller.faults.corrupt_slots = {5}
    with pytest.raises(DeviceError, match="slot 5 reads back CRC-32"):
        client.upload_and_verify(patterns(8, mini_rig.num_leds))


def test_nak_becomes_a_clear_device_error(rig_device):
    _, client = rig_device
    with pytest.raises(DeviceError, match="refused SHOW: the slot is not completely uploaded"):
        client.show(9)
    with pytest.raises(DeviceError, match="refused CHECKSUM"):
        client.checksum(0)
    assert client.status().error_count == 2


def test_bad_arguments_are_refused_before_the_line(rig_device, mini_rig):
    _, client = rig_device
    with pytest.raises(LumistageError, match=r"must be \(640,\) uint8"):
        client.upload_pattern(0, np.zeros(10, np.uint8))
    with pytest.raises(LumistageError, match="slot 64 is out of range"):
        client.show(64)
    with pytest.raises(LumistageError, match="LED indices"):
        client.set_leds([640], [1])
    with pytest.raises(LumistageError, match="do not fit the 64 slots"):
        client.upload_and_verify(np.zeros((65, mini_rig.num_leds), np.uint8))


def test_dropped_reply_is_retried_and_applied_once(rig_device, mini_rig):
    handle, client = rig_device
    client.upload_pattern(0, patterns(1, mini_rig.num_leds)[0])
    applied = handle.controller.requests_applied
    handle.controller.faults.drop_replies = 1
    client.show(0)
    assert client.retransmissions >= 1  # more only if this machine starves the device thread
    assert handle.controller.requests_applied == applied + 1  # the repeat was answered from the cache
    assert client.status().shown_slot == 0


def test_a_repeated_upload_chunk_is_not_applied_twice(mini_rig):
    """Chunked upload (a device with 100-byte frames) with a lost reply in the middle."""
    controller = VirtualLedController(mini_rig.num_leds, max_payload=100)
    with serve_controller(controller) as handle, LedControllerClient.open(handle.url, timeout=0.3) as client:
        assert client.info().max_payload == 100
        pat = patterns(1, mini_rig.num_leds, seed=3)[0]
        controller.faults.drop_replies = 1
        client.upload_pattern(4, pat)  # 7 chunks; without the cache the repeat would get BAD_OFFSET
        assert client.retransmissions >= 1
        assert client.checksum(4) == zlib.crc32(pat.tobytes())
        client.set_leds(list(range(0, 640, 2)), [9] * 320)  # 320 entries split over 4 SET_LEDS frames
        assert np.flatnonzero(controller.led_state()).tolist() == list(range(0, 640, 2))


def test_lost_request_corrupt_reply_and_garbage_on_the_line_are_survived(rig_device):
    handle, client = rig_device
    faults = handle.controller.faults
    faults.drop_requests = 1
    assert client.info().num_leds == 640
    faults.corrupt_replies = 1
    assert client.status().leds_on == 0
    faults.garbage_replies = 3
    for _ in range(3):
        assert client.info().slots == 64
    assert client.retransmissions >= 2
    assert handle.controller.faults.garbage_replies == 0


def test_a_device_that_stops_answering_gives_device_error_within_the_budget(rig_device, mini_rig):
    handle, client = rig_device
    client.upload_pattern(0, patterns(1, mini_rig.num_leds)[0])
    handle.controller.faults.answer_limit = 2  # answers two more requests, then dies mid-capture
    client.show(0)
    client.all_off()
    start = time.monotonic()
    with pytest.raises(DeviceError) as caught:
        client.show(0)
    elapsed = time.monotonic() - start
    assert str(caught.value) == (f"LED controller at {handle.url} stopped answering after 3 retries "
                                 "(timeout 0.3 s, command SHOW)")
    assert 4 * 0.3 - 0.05 < elapsed < 4 * 0.3 + 1.0  # 1 try + 3 retries of 0.3 s each


def test_a_vanished_device_is_a_device_error(rig_device):
    handle, client = rig_device
    handle.stop()
    with pytest.raises(DeviceError, match=re.escape(f"LED controller at {handle.url}")):
        client.status()


def test_open_errors_are_device_errors(tmp_path):
    with pytest.raises(DeviceError, match="cannot open the LED controller at"):
        LedControllerClient.open(str(tmp_path / "no-such-tty"))
    free = socket.socket()
    free.bind(("127.0.0.1", 0))
    port = free.getsockname()[1]
    free.close()  # nobody listens there now
    with pytest.raises(DeviceError, match=f"cannot open the LED controller at socket://127.0.0.1:{port}"):
        LedControllerClient.open(f"socket://127.0.0.1:{port}")
    with serve_controller(VirtualLedController(10)) as handle:
        handle.controller.faults.silent = True
        with pytest.raises(DeviceError, match="stopped answering after 1 retries"):
            LedControllerClient.open(handle.url, timeout=0.1, retries=1)


def test_thread_safety_concurrent_callers(rig_device, mini_rig):
    handle, short_timeout_client = rig_device
    short_timeout_client.close()
    client = LedControllerClient.open(handle.url, timeout=5.0)  # no retransmission even on a busy machine
    pats = patterns(4, mini_rig.num_leds, seed=5)
    errors: list[BaseException] = []

    def worker(k: int) -> None:
        try:
            for _ in range(10):
                client.upload_pattern(k, pats[k])
                assert client.checksum(k) == zlib.crc32(pats[k].tobytes())
                client.show(k)
                client.status()
        except BaseException as exc:  # reported to the main thread
            errors.append(exc)

    threads = [threading.Thread(target=worker, args=(k,)) for k in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=30)
    assert not errors
    assert client.retransmissions == 0 and client.status().error_count == 0
    assert client.status().uploaded_slots == [0, 1, 2, 3]
    client.close()


def test_full_rig_upload_is_chunked_at_the_protocol_maximum(full_rig):
    with start_virtual_controller(full_rig) as handle, LedControllerClient.open(handle.url) as client:
        pats = patterns(2, full_rig.num_leds, seed=7)  # 10,240 bytes: three 4,090-byte chunks
        client.upload_and_verify(pats)
        client.show(1)
        np.testing.assert_array_equal(handle.controller.led_state(), pats[1] / 255.0)


# ---- the device side, driven byte by byte over a raw line --------------------------------

def exchange(port: serial.Serial, data: bytes, expect: int, timeout: float = 1.0) -> list:
    port.write(data)
    parser = p.FrameParser()
    events: list = []
    deadline = time.monotonic() + timeout
    while len([e for e in events if isinstance(e, p.Frame)]) < expect and time.monotonic() < deadline:
        events += parser.feed(port.read(port.in_waiting or 1))
    return [e for e in events if isinstance(e, p.Frame)]


@pytest.mark.parametrize("kind", ["pty", "tcp"])
def test_device_resyncs_after_garbage_and_refuses_long_and_damaged_frames(kind):
    with serve_controller(VirtualLedController(32), port=None if kind == "pty" else 0) as handle:
        port = serial.serial_for_url(handle.url, timeout=0.05)
        try:
            replies = exchange(port, b"\x00\xa5\xff garbage \xa5" + p.encode_frame(1, p.Command.INFO), 1)
            assert replies[0].seq == 1 and replies[0].command == p.Command.ACK

            too_long = p.SYNC + bytes([1]) + (2).to_bytes(2, "little") + bytes([p.Command.UPLOAD_PATTERN])
            too_long += (5000).to_bytes(2, "little")
            replies = exchange(port, too_long + b"\x11" * 100 + p.encode_frame(3, p.Command.STATUS), 2)
            nak = p.NAK_BODY.unpack(replies[0].payload)
            assert replies[0].command == p.Command.NAK and nak == (
                p.Command.UPLOAD_PATTERN, p.ErrorCode.FRAME_TOO_LONG, p.MAX_PAYLOAD)
            assert replies[1].seq == 3 and replies[1].command == p.Command.ACK

            damaged = bytearray(p.encode_frame(4, p.Command.ALL_OFF))
            damaged[-1] ^= 0x80
            replies = exchange(port, bytes(damaged), 1)
            assert replies[0].seq == 4 and p.NAK_BODY.unpack(replies[0].payload)[1] == p.ErrorCode.BAD_CRC

            replies = exchange(port, p.encode_frame(5, p.Command.ALL_OFF, version=2), 1)
            assert p.NAK_BODY.unpack(replies[0].payload)[1:] == (p.ErrorCode.BAD_VERSION, 1)
            replies = exchange(port, p.encode_frame(6, 0x7E), 1)
            assert p.NAK_BODY.unpack(replies[0].payload)[1:] == (p.ErrorCode.UNKNOWN_COMMAND, 0x7E)
            replies = exchange(port, p.encode_frame(7, p.Command.SHOW, b"\x01"), 1)
            assert p.NAK_BODY.unpack(replies[0].payload)[1:] == (p.ErrorCode.BAD_LENGTH, 1)
        finally:
            port.close()


def test_device_drops_a_stalled_frame_and_answers_the_next_one():
    with serve_controller(VirtualLedController(8)) as handle:
        port = serial.serial_for_url(handle.url, timeout=0.05)
        try:
            stalled = p.encode_frame(1, p.Command.UPLOAD_PATTERN, bytes(10))[:12]  # the rest never comes
            port.write(stalled)
            time.sleep(p.FRAME_GAP_S + 0.1)
            replies = exchange(port, p.encode_frame(2, p.Command.INFO), 1)
            assert [r.seq for r in replies] == [2]
        finally:
            port.close()


def test_upload_protocol_rules_on_the_device():
    dev = VirtualLedController(10, slots=2)

    def ask(seq: int, command: p.Command, payload: bytes) -> tuple[int, ...] | bytes:
        (reply,) = p.FrameParser().feed(dev.receive(p.encode_frame(seq, command, payload)))
        if reply.command == p.Command.NAK:
            return p.NAK_BODY.unpack(reply.payload)[1:]
        return reply.payload[1:]

    up = p.UPLOAD_HEADER.pack
    assert ask(1, p.Command.UPLOAD_PATTERN, up(0, 0) + bytes(4)) == p.UPLOAD_ACK.pack(0, 4)
    assert ask(2, p.Command.UPLOAD_PATTERN, up(0, 6) + bytes(2)) == (p.ErrorCode.BAD_OFFSET, 4)
    assert ask(3, p.Command.UPLOAD_PATTERN, up(0, 4) + bytes(7)) == (p.ErrorCode.OUT_OF_RANGE, 10)
    assert ask(4, p.Command.UPLOAD_PATTERN, up(2, 0) + bytes(1)) == (p.ErrorCode.BAD_SLOT, 2)
    assert ask(5, p.Command.SHOW, p.SLOT.pack(0)) == (p.ErrorCode.SLOT_EMPTY, 4)
    assert ask(6, p.Command.UPLOAD_PATTERN, up(0, 4) + bytes(range(6))) == p.UPLOAD_ACK.pack(0, 10)
    assert ask(7, p.Command.SHOW, p.SLOT.pack(0)) == p.SLOT.pack(0)
    assert ask(8, p.Command.SET_LEDS, p.SET_LEDS_HEADER.pack(0, 1) + p.SET_LEDS_ENTRY.pack(10, 1)) == (
        p.ErrorCode.OUT_OF_RANGE, 10)
    # without the CLEAR flag the listed LEDs change and the others keep their values
    assert ask(9, p.Command.SET_LEDS, p.SET_LEDS_HEADER.pack(0, 1) + p.SET_LEDS_ENTRY.pack(0, 255)) == (
        p.LEDS_ON.pack(6))
    assert dev.led_state()[[0, 9]].tolist() == [1.0, 5 / 255]


def test_a_slow_device_late_replies_do_not_confuse_the_next_request(rig_device, mini_rig):
    handle, client = rig_device
    client.upload_pattern(1, patterns(1, mini_rig.num_leds)[0])
    handle.controller.faults.reply_delay_s = 0.4  # longer than the client's 0.3 s timeout
    client.show(1)
    handle.controller.faults.reply_delay_s = 0.0
    assert client.retransmissions >= 1
    status = client.status()  # a late duplicate reply to SHOW may arrive now: it has the old seq
    assert status.shown_slot == 1 and status.uploaded_slots == [1]
    assert client.checksum(1) == zlib.crc32(patterns(1, mini_rig.num_leds)[0].tobytes())


def test_a_device_that_comes_back_answers_again(rig_device):
    handle, client = rig_device
    handle.controller.faults.answer_limit = 0
    with pytest.raises(DeviceError, match="stopped answering"):
        client.all_off()
    assert handle.controller.faults.silent
    handle.controller.faults.silent = False  # power restored, cable replugged
    assert client.status().leds_on == 0
    with LedControllerClient.open(handle.url, timeout=0.3) as again:  # a new host replaces the old one
        assert again.info().num_leds == 640


def test_device_never_answers_an_echoed_reply():
    dev = VirtualLedController(4)
    assert dev.receive(p.ack_frame(1, p.Command.INFO)) == b""
    assert dev.receive(p.nak_frame(2, p.Command.SHOW, p.ErrorCode.BAD_SLOT, 64)) == b""
    assert dev.error_count == 2


class FutureController(VirtualLedController):
    """A device of a later protocol version: INFO says 2, or every request is NAK BAD_VERSION."""

    def __init__(self, nak_everything: bool) -> None:
        super().__init__(8)
        self.nak_everything = nak_everything

    def apply(self, frame: p.Frame) -> bytes:
        if self.nak_everything:
            return p.nak_frame(frame.seq, frame.command, p.ErrorCode.BAD_VERSION, 2)
        reply = super().apply(frame)
        return p.encode_frame(frame.seq, p.Command.ACK, reply[8:9] + b"\x02" + reply[10:-4])


@pytest.mark.parametrize("nak_everything", [False, True])
def test_a_device_of_another_protocol_version_is_refused(nak_everything):
    handle = serve_controller(FutureController(nak_everything))
    with handle, pytest.raises(DeviceError, match="speaks protocol version 2; Lumistage speaks 1"):
        LedControllerClient.open(handle.url, timeout=0.3)
