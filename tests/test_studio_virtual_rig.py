"""The studio's virtual rig: its LED controller in a process of its own, started and stopped with
the connection, never left behind, and failing as a real controller fails when it dies."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
import zlib
from pathlib import Path

import numpy as np
import pytest

from app.studio.session_state import Step, StepState
from app.studio.virtual_rig import open_virtual_rig, start_controller_process
from pipeline.device import LedControllerClient
from pipeline.errors import DeviceError

ROOT = Path(__file__).resolve().parents[1]
pytestmark = pytest.mark.skipif(os.name != "posix", reason="the studio's virtual rig serves on a pty")


def gone(pid: int, within_s: float = 10.0) -> bool:
    """Whether process ``pid`` has ended (and been reaped, or is a zombie of a dead parent)."""
    deadline = time.monotonic() + within_s
    while time.monotonic() < deadline:
        try:
            with open(f"/proc/{pid}/stat") as f:
                if f.read().split()[2] == "Z":
                    return True
        except OSError:
            return True
        time.sleep(0.05)
    return False


def test_the_controller_process_serves_the_protocol_and_stops(mini_rig):
    client, process = open_virtual_rig(mini_rig, LedControllerClient)
    try:
        assert process.running and process.pid != os.getpid()
        assert process.controller is client
        info = client.info()
        assert info.num_leds == 640 and "rig mini" in info.firmware
        pattern = np.arange(640, dtype=np.int64).astype(np.uint8)
        client.upload_and_verify(pattern[None])
        assert client.checksum(0) == zlib.crc32(pattern.tobytes())  # what the other process holds
        client.show(0)
        assert np.array_equal(process.controller.led_state(), pattern / 255.0)
        client.set_leds([300], [255])
        assert client.status().leds_on == 1
        state = process.controller.led_state()
        assert state[300] == 1.0 and np.count_nonzero(state) == 1
    finally:
        client.close()
        process.stop()
    assert not process.running and process.proc.returncode == 0  # stopped by closing its stdin
    assert gone(process.pid)


def test_a_controller_process_that_dies_stops_answering_clearly(mini_rig):
    client, process = open_virtual_rig(mini_rig, LedControllerClient, timeout=0.3)
    try:
        client.all_off()
        process.proc.kill()
        process.proc.wait()
        with pytest.raises(DeviceError,
                           match=r"LED controller at /dev/pts/\d+ (was disconnected|stopped answering)"):
            client.set_leds([1], [255])
    finally:
        client.close()
        process.stop()


def test_a_bad_rig_file_says_why_the_process_did_not_start(mini_rig, tmp_path):
    from dataclasses import replace

    broken = replace(mini_rig, path="", source={"format": "not a rig"})
    with pytest.raises(DeviceError, match=r"LED controller process did not start: .*format"):
        start_controller_process(broken)


def test_the_controller_process_ends_with_a_studio_that_is_killed(tmp_path):
    # a parent that dies without stopping it: the OS closes the child's stdin, the child ends
    script = ("from pipeline.physics.rig import load_rig\n"
              "from app.studio.virtual_rig import start_controller_process\n"
              "p = start_controller_process(load_rig('mini'))\n"
              "print(p.pid, flush=True)\n"
              "import time; time.sleep(60)\n")
    parent = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE, text=True,
                              env={**os.environ, "PYTHONPATH": str(ROOT)}, cwd=ROOT)
    try:
        child = int(parent.stdout.readline())
        assert not gone(child, 0.5)
        parent.send_signal(signal.SIGKILL)
        parent.wait()
        assert gone(child), f"controller process {child} outlived the killed studio"
    finally:
        if parent.poll() is None:
            parent.kill()
        parent.stdout.close()


def test_studio_connects_lights_captures_and_stops_the_process(studio_window, qtbot, tmp_path):
    from pipeline.acquisition.session import Session

    w = studio_window()
    process = w.state.virtual
    pid = process.pid
    assert process.running and w.state.device_url.startswith("/dev/pts/")
    rig = w.panels[Step.RIG]
    rig.led_spin.setValue(37)
    rig.led_button.click()
    qtbot.waitUntil(lambda: rig.layout_view.values is not None and rig.layout_view.values[37] > 0,
                    timeout=10_000)
    assert w.state.client.status().leds_on == 1  # the device process lit it
    w.panels[Step.PATTERNS].load("mini-16")
    qtbot.waitUntil(lambda: w.state.model is not None and not w.pool.busy(), timeout=20_000)
    qtbot.waitUntil(w.panels[Step.PATTERNS].upload_button.isEnabled, timeout=10_000)  # else lost
    w.panels[Step.PATTERNS].upload_button.click()
    qtbot.waitUntil(lambda: w.state.step_state(Step.PATTERNS) == StepState.DONE, timeout=20_000)
    cap = w.panels[Step.CAPTURE]
    folder = tmp_path / "sessions" / "in-a-process"
    cap.set_session_folder(folder)
    cap.binning.setValue(8)
    qtbot.waitUntil(cap.start_button.isEnabled, timeout=10_000)  # a click on it disabled is lost
    cap.start_button.click()
    qtbot.waitUntil(lambda: w.state.step_state(Step.CAPTURE) == StepState.DONE, timeout=120_000)
    session = Session.open(folder)
    assert session.complete and session.image(3).max() > 0  # the camera saw the LEDs it was told
    rig.disconnect_device()
    assert w.state.virtual is None and gone(pid)
    rig.connect_device()  # a new process for the new connection
    qtbot.waitUntil(lambda: w.state.step_state(Step.RIG) == StepState.DONE, timeout=30_000)
    again = w.state.virtual.pid
    assert again != pid
    w.close()
    assert gone(again)


def test_a_controller_that_dies_during_a_capture_keeps_what_was_taken(studio_window, qtbot, tmp_path):
    from pipeline.acquisition.session import Session

    w = studio_window()
    w.panels[Step.PATTERNS].load("mini-16")
    qtbot.waitUntil(lambda: w.state.model is not None and not w.pool.busy(), timeout=20_000)
    cap = w.panels[Step.CAPTURE]
    folder = tmp_path / "sessions" / "dies"
    cap.set_session_folder(folder)
    cap.binning.setValue(8)
    record_image = Session.record_image

    def record_then_die(self, *args, **kwargs):
        rec = record_image(self, *args, **kwargs)
        if len(self.completed()) == 3:  # from the capture's own thread: deterministic
            w.state.virtual.proc.kill()
        return rec

    Session.record_image = record_then_die
    try:
        with qtbot.waitSignal(w.sink.reported, timeout=60_000) as blocker:
            cap.start_button.click()
    finally:
        Session.record_image = record_image
    message = blocker.args[0].message
    assert "was disconnected" in message or "stopped answering" in message
    assert "keeps 3 of 16 images" in message
    qtbot.waitUntil(lambda: cap.worker is None, timeout=30_000)
    assert w.state.step_state(Step.CAPTURE) == StepState.ATTENTION
    assert len(Session.open(folder).completed()) == 3
