"""The Rig and Capture steps' device pickers: the virtual entries first, then what discovery finds on a
worker thread (serial ports; GenICam cameras from the simulated GenTL producer), with Refresh."""

from __future__ import annotations

import threading
from pathlib import Path

import pytest

from app.studio.session_state import Step

genicam = pytest.importorskip("genicam")


@pytest.fixture(autouse=True)
def fresh_settings(tmp_path, monkeypatch):
    monkeypatch.setenv("LUMISTAGE_SETTINGS", str(tmp_path / "settings.ini"))
    monkeypatch.setenv("LUMISTAGE_LOG_DIR", str(tmp_path / "logs"))


@pytest.fixture
def ports(monkeypatch):
    """pyserial's port list, replaced: the ports it returns and the threads that asked."""
    from serial.tools import list_ports
    from serial.tools.list_ports_common import ListPortInfo

    state = {"ports": [], "threads": []}

    def comports():
        state["threads"].append(threading.current_thread())
        return list(state["ports"])

    def usb(device, serial):
        p = ListPortInfo(device, skip_link_detection=True)
        p.vid, p.pid, p.serial_number, p.description = 0x0403, 0x6001, serial, "FT232R USB UART"
        return p

    state["usb"] = usb
    monkeypatch.setattr(list_ports, "comports", comports)
    return state


@pytest.fixture
def window(studio_window, ports):
    return studio_window()


def test_rig_step_lists_serial_ports_off_the_gui_thread_and_refreshes(window, qtbot, ports):
    picker = window.panels[Step.RIG].device_picker
    qtbot.waitUntil(lambda: bool(ports["threads"]) and picker.refresh_button.isEnabled(), timeout=10_000)
    assert threading.main_thread() not in ports["threads"]  # the probe ran on a worker
    assert picker.combo.itemText(0) == "virtual" and picker.value() == "virtual" and picker.found == []
    ports["ports"] = [ports["usb"]("/dev/ttyUSB7", "A10K5XYZ")]
    picker.refresh_button.click()
    qtbot.waitUntil(lambda: picker.combo.count() == 2, timeout=10_000)
    assert picker.combo.itemText(1) == "/dev/ttyUSB7 (FT232R USB UART, USB 0403:6001, serial A10K5XYZ)"
    assert picker.value() == "virtual"  # a refresh keeps the choice
    picker.combo.setCurrentIndex(1)
    assert picker.value() == "/dev/ttyUSB7"
    ports["ports"] = []
    picker.refresh_button.click()
    qtbot.waitUntil(lambda: picker.combo.count() == 1, timeout=10_000)
    assert picker.value() == "/dev/ttyUSB7"  # gone from the list, still what was chosen
    window.panels[Step.RIG].url_edit.setText("socket://127.0.0.1:9")
    assert picker.value() == "socket://127.0.0.1:9"  # any URL can be typed


def test_capture_step_lists_genicam_cameras_after_the_virtual_ones(window, qtbot, monkeypatch):
    monkeypatch.setenv("GENICAM_GENTL64_PATH", str(Path(genicam.__file__).parent))
    window.show_step(Step.CAPTURE)
    cap = window.panels[Step.CAPTURE]
    picker = cap.camera_picker
    qtbot.waitUntil(lambda: len(picker.found) == 3, timeout=20_000)
    specs = [picker.combo.itemData(i) for i in range(picker.combo.count())]
    assert specs[:4] == ["virtual:glossy-checker", "virtual:brushed-metal", "virtual:leather",
                         "virtual:woven-fabric"]
    assert specs[4:] == ["genicam:0", "genicam:1", "genicam:2"]
    assert picker.combo.itemText(5) == "GenICam Machine Vision Games Ltd. Viky, serial 1"
    assert picker.value() == "virtual:glossy-checker"  # the default stays the virtual camera
    picker.select("genicam:1")
    # the simulated camera has no ExposureTime: opening it says so, naming the node
    with qtbot.waitSignal(window.sink.reported, timeout=20_000) as blocker:
        cap.preview_button.click()
    assert "ExposureTime" in blocker.args[0].message
