"""The main window and its panels on the virtual rig: steps, shortcuts, settings, errors, capture."""

from __future__ import annotations

import zlib
from pathlib import Path

import numpy as np
import pytest
from PySide6.QtCore import Qt

from app.studio.session_state import STEPS, Step, StepState


@pytest.fixture(autouse=True)
def fresh_settings(tmp_path, monkeypatch):
    monkeypatch.setenv("LUMISTAGE_SETTINGS", str(tmp_path / "settings.ini"))
    monkeypatch.setenv("LUMISTAGE_LOG_DIR", str(tmp_path / "logs"))


def make_window(qtbot, tmp_path: Path, connect: bool = True):
    from app.studio.main_window import MainWindow
    from app.studio.settings import Settings

    settings = Settings()
    settings.set("sessions_root", str(tmp_path / "sessions"))
    w = MainWindow(settings=settings, connect_virtual=connect, install_hooks=False)
    qtbot.addWidget(w)
    w.show()
    if connect:
        qtbot.waitUntil(lambda: w.state.step_state(Step.RIG) == StepState.DONE, timeout=20_000)
        # the connect marks the rig done before its finish re-enables Connect: a click in
        # between would be lost
        qtbot.waitUntil(w.panels[Step.RIG].connect_button.isEnabled, timeout=10_000)
    return w


@pytest.fixture
def window(qtbot, tmp_path):
    w = make_window(qtbot, tmp_path)
    yield w
    w.close()
    assert not w.pool.active


def test_steps_in_order_with_state_and_shortcuts(window, qtbot):
    w = window
    assert [w.step_list.item(i).text().split("\n")[0] for i in range(7)] == [
        "1. Rig", "2. Calibrate", "3. Patterns", "4. Capture", "5. Reconstruct", "6. Preview", "7. Export"]
    assert [type(w.panels[s]).__name__ for s in STEPS] == [
        "RigPanel", "CalibratePanel", "PatternsPanel", "CapturePanel", "ReconstructPanel", "PreviewPanel",
        "ExportPanel"]
    # connected to the virtual rig by default, and the step list says so
    assert "mini on virtual rig" in w.step_list.item(0).text()
    assert "640 LEDs" in w.panels[Step.RIG].info_text.toPlainText()
    assert "none yet" in w.session_label.text()
    w.activateWindow()
    qtbot.waitUntil(w.isActiveWindow, timeout=5000)
    for i, step in enumerate(STEPS):
        qtbot.keyClick(w.step_list, Qt.Key.Key_1 + i, Qt.KeyboardModifier.ControlModifier)
        assert w.current_step() == step
    w.panels[Step.RIG].next_button.click()
    assert w.current_step() == Step.CALIBRATE


def test_rig_panel_lights_one_led_on_the_virtual_controller(window, qtbot):
    rig_panel = window.panels[Step.RIG]
    ctrl = window.state.virtual.controller
    rig_panel.led_spin.setValue(37)
    rig_panel.value_spin.setValue(128)
    rig_panel.led_button.click()
    qtbot.waitUntil(lambda: ctrl.led_state()[37] > 0, timeout=5000)
    state = ctrl.led_state()
    assert state[37] == pytest.approx(128 / 255)
    assert np.count_nonzero(state) == 1
    qtbot.waitUntil(lambda: rig_panel.layout_view.values[37] == pytest.approx(128 / 255), timeout=5000)
    rig_panel.off_button.click()
    qtbot.waitUntil(lambda: not ctrl.led_state().any(), timeout=5000)


def test_a_bad_device_url_reaches_the_user(window, qtbot):
    rig_panel = window.panels[Step.RIG]
    rig_panel.url_edit.setText("socket://127.0.0.1:9")
    with qtbot.waitSignal(window.sink.reported, timeout=20_000) as blocker:
        rig_panel.connect_button.click()
    rep = blocker.args[0]
    assert rep.title == "Connecting to socket://127.0.0.1:9"
    assert not rep.internal and "127.0.0.1:9" in rep.message
    assert window.error_box.isVisibleTo(window)
    assert rep.message in window.error_label.text()
    assert window.state.step_state(Step.RIG) == StepState.ATTENTION
    assert any(rep.message in line for line in window.log_panel.lines())


def test_the_model_picker_shows_the_loaded_model_and_offers_the_rigs_own(window, qtbot):
    p = window.panels[Step.PATTERNS]
    p.load("mini-16-pca")
    qtbot.waitUntil(lambda: window.state.model is not None and not window.pool.busy(), timeout=20_000)
    assert p.model_combo.currentData() == "mini-16-pca"  # the picker says what is loaded
    window.panels[Step.RIG].select_rig("kang2018")
    assert window.state.model is None  # unloaded: made for mini
    assert p.model_combo.currentData() == "kang2018-32"  # a model made for the new rig
    qtbot.waitUntil(p.load_button.isEnabled, timeout=20_000)  # disabled while a load runs
    p.load_button.click()
    qtbot.waitUntil(lambda: window.state.model is not None, timeout=60_000)
    assert window.state.model.rig_name == "kang2018" and p.model_combo.currentData() == "kang2018-32"


def test_model_for_another_rig_is_refused_clearly(window, qtbot):
    window.panels[Step.RIG].select_rig("kang2018-gt")
    assert window.state.rig.name == "kang2018-gt"
    with qtbot.waitSignal(window.sink.reported, timeout=20_000) as blocker:
        window.panels[Step.PATTERNS].load("mini-16")
    assert "made for rig 'mini'" in blocker.args[0].message
    assert window.state.model is None
    assert window.state.step_state(Step.PATTERNS) == StepState.ATTENTION


def test_patterns_gallery_and_upload(window, qtbot):
    p = window.panels[Step.PATTERNS]
    p.load("mini-16")
    qtbot.waitUntil(lambda: window.state.model is not None and not window.pool.busy(), timeout=20_000)
    names = list(p.gallery.columns)
    assert names == ["learned (mini-16)", "PCA (mini-16-pca)"]
    qtbot.waitUntil(lambda: p.gallery.complete, timeout=5000)
    assert len(p.gallery.views) == 32
    p.upload_button.click()
    qtbot.waitUntil(lambda: window.state.step_state(Step.PATTERNS) == StepState.DONE, timeout=20_000)
    ctrl = window.state.virtual.controller
    expected = window.state.model.patterns_uint8()
    for k in (0, 15):
        assert window.state.client.checksum(k) == zlib.crc32(expected[k].tobytes())  # read from the device
    # Rig ▸ Show pattern lights pattern 3 on the controller
    rig_panel = window.panels[Step.RIG]
    assert rig_panel.pattern_button.isEnabled() and rig_panel.pattern_spin.maximum() == 16
    rig_panel.pattern_spin.setValue(3)
    rig_panel.pattern_button.click()
    qtbot.waitUntil(lambda: np.array_equal(ctrl.led_state(), expected[2] / 255.0), timeout=5000)


def test_settings_remember_rig_device_and_recent_sessions(tmp_path):
    from app.studio.settings import MAX_RECENT, Settings

    s = Settings()
    assert s.get("rig") == "mini" and s.get("device_url") == "virtual"
    s.set("rig", "kang2018-gt")
    s.set("exposure_ms", 2.5)
    for i in range(MAX_RECENT + 3):
        s.add_recent_session(tmp_path / f"s{i}")
    s.add_recent_session(tmp_path / "s4")
    s.sync()
    again = Settings()
    assert again.get("rig") == "kang2018-gt"
    assert again.get("exposure_ms") == 2.5
    recent = again.recent_sessions()
    assert len(recent) == MAX_RECENT
    assert recent[0].endswith("s4") and recent.count(recent[0]) == 1
    again.qs.setValue("exposure_ms", "not a number")
    assert again.get("exposure_ms") == 10.0  # a damaged value falls back to its default
    with pytest.raises(KeyError):
        again.set("no_such_key", 1)


def test_capture_cancel_then_resume_keeps_the_photographs(window, qtbot, tmp_path, monkeypatch):
    from pipeline.acquisition.session import Session

    w = window
    w.panels[Step.PATTERNS].load("mini-16")
    qtbot.waitUntil(lambda: w.state.model is not None and not w.pool.busy(), timeout=20_000)
    cap = w.panels[Step.CAPTURE]
    folder = tmp_path / "sessions" / "cancel-resume"
    cap.set_session_folder(folder)
    cap.binning.setValue(8)
    record_image = Session.record_image

    def record_then_cancel(self, *args, **kwargs):
        # Cancel from the capture's own thread once 3 images are on disk: the GUI thread's
        # queued events can arrive after a fast capture has already finished.
        rec = record_image(self, *args, **kwargs)
        if len(self.completed()) >= 3 and cap.worker is not None:
            cap.worker.cancel()
        return rec

    monkeypatch.setattr(Session, "record_image", record_then_cancel)
    assert cap.start_button.isEnabled()
    cap.start_button.click()
    qtbot.waitUntil(lambda: cap.worker is not None, timeout=30_000)
    qtbot.waitUntil(lambda: cap.worker is None, timeout=60_000)
    monkeypatch.undo()
    state, note = w.state.steps[Step.CAPTURE]
    assert state == StepState.ATTENTION and "Resume" in note
    from pipeline.acquisition.session import Session

    session = Session.open(folder)
    kept = {i: r.sha256 for i, r in session.records().items()}
    assert 3 <= len(kept) < 16
    assert cap.resume_button.isEnabled()
    cap.resume_button.click()
    qtbot.waitUntil(lambda: w.state.step_state(Step.CAPTURE) == StepState.DONE, timeout=60_000)
    session = Session.open(folder)
    assert session.complete
    assert all(session.records()[i].sha256 == h for i, h in kept.items())  # not retaken
    assert cap.stack.slider.maximum() == 15
    assert str(folder.resolve()) in w.settings.recent_sessions()
    assert folder.name in w.session_label.text()


def test_open_command_says_a_bad_folder_on_the_terminal_and_in_the_window(tmp_path, capsys, monkeypatch):
    import app.studio.application as application
    from app.cli.main import main

    opened = []
    monkeypatch.setattr(application, "run_studio", lambda maps=None, connect_virtual=True:
                        opened.append(maps) or 0)
    assert main(["open", str(tmp_path)]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [f"lumistage: error: {tmp_path}: not a Lumistage maps folder (no maps.json)"]
    assert opened == [str(tmp_path)]  # the window opens too and says it (tests/test_studio_layout.py)
    assert main(["open", str(tmp_path / "gone")]) == 1
    gone = tmp_path / "gone"
    assert capsys.readouterr().err.strip() == f"lumistage: error: {gone}: the folder does not exist"


def test_calibrate_panel_shows_a_calibration_and_refuses_another_rigs(window, qtbot, tmp_path):
    from pipeline.calibration.model import Calibration
    from pipeline.physics.rig import load_rig

    cal = Calibration.new(window.state.rig)
    cal.albedo_scale = 1.25
    cal.albedo_info = {"patch_albedo": 0.8}
    cal.color_matrix = np.diag([1.1, 1.0, 0.9])
    cal.color_info = {"residual": 0.004}
    path = cal.save(tmp_path / "calibration.json")
    panel = window.panels[Step.CALIBRATE]
    panel.load(path)
    assert window.state.calibration_path == path
    # partial, yet done: calibration is optional on the virtual rig (nominal values otherwise)
    assert window.state.steps[Step.CALIBRATE] == (StepState.DONE, "colour, albedo calibrated")
    assert "albedo scale 1.2500" in panel.rows["albedo"][1].text()
    assert "1.100 0.000 0.000" in panel.rows["color"][1].text()
    assert panel.rows["albedo"][2].text() == "just now"
    assert panel.rows["camera"][1].text().startswith("not calibrated")
    other = Calibration.new(load_rig("kang2018-gt")).save(tmp_path / "other.json")
    with qtbot.waitSignal(window.sink.reported, timeout=5000) as blocker:
        panel.load(other)
    assert "calibration was made for rig 'kang2018-gt'" in blocker.args[0].message


def test_preview_opens_maps_and_drives_the_viewport(window, qtbot, tmp_path):
    from pipeline.acquisition.samples import builtin_sample
    from pipeline.maps.render import DiskLight
    from pipeline.maps.svbrdf import save_maps

    folder = save_maps(builtin_sample("leather", 32), tmp_path / "maps")
    window.open_maps(folder)
    assert window.current_step() == Step.PREVIEW
    pre = window.panels[Step.PREVIEW]
    assert pre.viewer.maps is not None and pre.viewer.maps.shape == (32, 32)
    assert window.state.step_state(Step.PREVIEW) == StepState.DONE
    assert not pre.compare_button.isEnabled()  # no ground truth beside these maps
    if pre.relight is not None:
        assert pre.relight.maps() is not None
        pre.light_kind.setCurrentIndex(pre.light_kind.findData("disk"))
        pre.radius.setValue(25.0)
        light = pre.relight.light()
        assert isinstance(light, DiskLight) and light.radius == 25.0
        pre.exposure.setValue(1.5)
        assert pre.relight.exposure() == 1.5
        assert "light at" in pre.relight_info.text()


def test_quitting_during_a_capture_waits_for_it_and_frees_the_session(qtbot, tmp_path):
    w = make_window(qtbot, tmp_path)
    w.panels[Step.PATTERNS].load("mini-16")
    qtbot.waitUntil(lambda: w.state.model is not None and not w.pool.busy(), timeout=20_000)
    cap = w.panels[Step.CAPTURE]
    folder = tmp_path / "sessions" / "quit"
    cap.set_session_folder(folder)
    cap.binning.setValue(8)
    cap.start_button.click()
    qtbot.waitUntil(lambda: cap.worker is not None, timeout=30_000)
    worker = cap.worker

    def pause_after_first_photograph(event) -> None:
        # Deterministic on any machine speed: the worker pauses at its next yield, so the
        # capture is still unfinished when the window quits (a cancel wakes a paused worker).
        if getattr(event, "stage", "") == "image" and len(cap.session.completed()) >= 1:
            worker.pause()

    worker.signals.yielded.connect(pause_after_first_photograph)
    qtbot.waitUntil(lambda: worker.token.paused, timeout=60_000)
    ctrl = w.state.virtual.controller
    w.close()  # cancels and waits for the capture, switches the LEDs off, closes the device
    assert not w.pool.active and w.pool.pool.activeThreadCount() == 0
    assert not ctrl.led_state().any()
    from pipeline.acquisition.session import Session

    session = Session.open(folder)
    assert 1 <= len(session.completed()) < 16
    assert not (folder / ".lock").exists() and not any(folder.glob("*.lock"))


def test_a_capture_with_clipped_highlights_says_so_in_the_capture_step(window, tmp_path, mini_rig):
    """A session whose pixels stayed saturated at every exposure finishes DONE, with a step note
    that points at the capture's last line (which says what was clipped and what to do)."""
    from pipeline.acquisition.capture import CaptureOptions, run_capture
    from pipeline.acquisition.hdr import BracketSettings
    from pipeline.acquisition.samples import builtin_sample
    from pipeline.acquisition.session import Session
    from pipeline.acquisition.virtual_camera import VirtualCamera
    from pipeline.device import LedControllerClient, start_virtual_controller

    sample = builtin_sample("brushed-metal", 32)
    patterns = np.full((2, mini_rig.num_leds), 255, np.uint8)
    handle = start_virtual_controller(mini_rig)
    with handle, LedControllerClient.open(handle.url) as client:
        camera = VirtualCamera(mini_rig, sample, handle.controller.led_state, binning=8)
        session = Session.create(tmp_path / "clipped", rig=mini_rig, kind="patterns",
                                 camera=camera.describe(), camera_model=camera.model, patterns=patterns,
                                 model={"name": "test", "sha256": "0" * 64})
        for _ in run_capture(session, camera, client, options=CaptureOptions(meter="once", aperture="fixed"),
                             bracket=BracketSettings(base_exposure_s=0.5, min_frames=1, max_frames=1)):
            pass
    cap = window.panels[Step.CAPTURE]
    cap.session = Session.open(tmp_path / "clipped")
    cap._done(tmp_path / "clipped")
    state, note = window.state.steps[Step.CAPTURE]
    assert state == StepState.DONE
    assert note == "2 photographs — highlights clipped: see the capture's last line"
    # the same capture with a gain that clips at one PWM period, the lens stop left to the capture
    handle = start_virtual_controller(mini_rig)
    with handle, LedControllerClient.open(handle.url) as client:
        camera = VirtualCamera(mini_rig, sample, handle.controller.led_state, binning=8, gain=24.0)
        session = Session.create(tmp_path / "stopped", rig=mini_rig, kind="patterns",
                                 camera=camera.describe(), camera_model=camera.model, patterns=patterns,
                                 model={"name": "test", "sha256": "0" * 64})
        for _ in run_capture(session, camera, client):
            pass
    cap.session = Session.open(tmp_path / "stopped")
    stop = cap.session.manifest["aperture"]["f_number"]
    cap._done(tmp_path / "stopped")
    assert window.state.steps[Step.CAPTURE][1] == f"2 photographs at f/{stop:g}, stopped down"
