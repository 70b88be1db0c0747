"""No stale or lost state (issue 18): every step mark and panel follows what it describes, a new
capture never lands in an old session, work is reloaded on restart, focus stays where it was."""

from __future__ import annotations

import datetime as dt
from pathlib import Path

import numpy as np
import pytest
from PySide6.QtWidgets import QAbstractSpinBox, QApplication, QComboBox, QLineEdit

from app.studio.session_state import Step, StepState


@pytest.fixture(autouse=True)
def fresh_settings(tmp_path, monkeypatch):
    monkeypatch.setenv("LUMISTAGE_SETTINGS", str(tmp_path / "settings.ini"))
    monkeypatch.setenv("LUMISTAGE_LOG_DIR", str(tmp_path / "logs"))


def make_window(qtbot, tmp_path: Path, connect: bool = True, **settings_values):
    from app.studio.main_window import MainWindow
    from app.studio.settings import Settings

    settings = Settings()
    settings.set("sessions_root", str(tmp_path / "sessions"))
    for key, value in settings_values.items():
        settings.set(key, value)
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


def idle(w, qtbot, timeout: int = 30_000) -> None:
    """Every job finished and its last report handled (the pool forgets a worker after that)."""
    qtbot.waitUntil(lambda: not w.pool.active, timeout=timeout)


def with_model(w, qtbot, name: str = "mini-16") -> None:
    """The remembered model is reloaded at start; wait for it (or load ``name``)."""
    idle(w, qtbot)
    if w.state.model is None:
        w.panels[Step.PATTERNS].load(name)
    qtbot.waitUntil(lambda: w.state.model is not None and not w.pool.active, timeout=30_000)


def capture(w, qtbot, binning: int = 8) -> None:
    cap = w.panels[Step.CAPTURE]
    cap.binning.setValue(binning)
    assert cap.start_button.isEnabled()
    cap.start_button.click()
    qtbot.waitUntil(lambda: cap.worker is not None, timeout=30_000)
    qtbot.waitUntil(lambda: cap.worker is None and not w.pool.active, timeout=90_000)


def fake_session(folder: Path, rig, maps: bool = False):
    """A session folder (manifest only) and, when asked, maps and ground truth beside it."""
    from pipeline.acquisition.geometry import PinholeCamera
    from pipeline.acquisition.samples import builtin_sample
    from pipeline.acquisition.session import Session
    from pipeline.maps.svbrdf import save_maps

    patterns = np.zeros((2, rig.num_leds), np.uint8)
    model = PinholeCamera.from_rig(rig.camera).resized(32, 25)  # the binning-8 mini camera
    camera = {"kind": "virtual", "sample": "leather", "binning": 8, "width": 32, "height": 25}
    truth = builtin_sample("leather", 16) if maps else None
    session = Session.create(folder, rig=rig, kind="patterns", camera=camera,
                             camera_model=model, patterns=patterns,
                             ground_truth=truth)
    if maps:
        save_maps(builtin_sample("leather", 16), folder / "maps")
    return session


# -- 1. a finished session never swallows a new capture --------------------------------------

def test_a_complete_session_never_swallows_a_new_capture(window, qtbot, tmp_path):
    from pipeline.acquisition.session import Session

    w = window
    with_model(w, qtbot)
    cap = w.panels[Step.CAPTURE]
    root = tmp_path / "sessions"
    assert cap.name_edit.text() == "session-001"
    capture(w, qtbot)
    first = root / "session-001"
    assert Session.open(first).complete
    assert cap.name_edit.text() == "session-002"  # moved on by itself

    # another sample under the old name: asked, nothing resumed, no photograph taken
    cap.camera_combo.setCurrentIndex(cap.camera_combo.findData("virtual:leather"))
    cap.name_edit.setText("session-001")
    shots = {i: r.sha256 for i, r in Session.open(first).records().items()}
    before = cap.progress.text()  # the first capture's own report
    cap.start_button.click()
    qtbot.wait(300)
    assert not cap.ask_box.isHidden() and "complete" in cap.ask_label.text()
    assert cap.worker is None and cap.ask_resume.isHidden()
    assert {i: r.sha256 for i, r in Session.open(first).records().items()} == shots
    # no "resumed ... session complete" report of a capture that took no photograph
    assert cap.progress.text() == before

    # the answer: a new session, with the new sample in it
    assert cap.ask_new.text() == "Capture into session-002"
    cap.ask_new.click()
    qtbot.waitUntil(lambda: cap.worker is not None, timeout=30_000)
    qtbot.waitUntil(lambda: cap.worker is None and not w.pool.active, timeout=90_000)
    second = Session.open(root / "session-002")
    assert second.complete and second.manifest["camera"]["sample"] == "leather"
    assert Session.open(first).manifest["camera"]["sample"] == "glossy-checker"
    assert w.state.session_folder == root / "session-002"
    assert cap.name_edit.text() == "session-003"


def test_an_unfinished_session_is_resumed_only_when_asked_and_with_its_own_sample(window, qtbot, tmp_path):
    w = window
    with_model(w, qtbot)
    cap = w.panels[Step.CAPTURE]
    folder = tmp_path / "sessions" / "half"
    cap.set_session_folder(folder)
    cap.binning.setValue(8)

    def cancel_after_two(event) -> None:
        if getattr(event, "stage", "") == "image" and len(cap.session.completed()) >= 2 and cap.worker:
            cap.cancel()

    cap.start_button.click()
    qtbot.waitUntil(lambda: cap.worker is not None, timeout=30_000)
    cap.worker.signals.yielded.connect(cancel_after_two)
    qtbot.waitUntil(lambda: cap.worker is None and not w.pool.active, timeout=60_000)
    assert cap.name_edit.text() == "half"  # unfinished: the name stays, Resume finishes it
    cap.camera_combo.setCurrentIndex(cap.camera_combo.findData("virtual:woven-fabric"))
    cap.start_button.click()
    qtbot.wait(200)
    assert cap.worker is None and not cap.ask_box.isHidden()
    assert "unfinished" in cap.ask_label.text() and "woven-fabric" in cap.ask_label.text()
    cap.ask_resume.click()
    qtbot.waitUntil(lambda: w.state.step_state(Step.CAPTURE) == StepState.DONE, timeout=90_000)
    assert cap.camera_combo.currentData() == "virtual:glossy-checker"  # the session's own sample
    assert cap.name_edit.text() == "half-002"


# -- 2. step marks and panels follow the state they describe ---------------------------------

def test_opening_another_session_clears_preview_and_export(window, qtbot, tmp_path):
    w = window
    rig = w.state.rig
    with_model(w, qtbot)
    fake_session(tmp_path / "sessions" / "with-maps", rig, maps=True)
    fake_session(tmp_path / "sessions" / "no-maps", rig)
    w.open_session(tmp_path / "sessions" / "with-maps")
    pre, exp = w.panels[Step.PREVIEW], w.panels[Step.EXPORT]
    qtbot.waitUntil(lambda: pre.truth is not None, timeout=10_000)
    pre.light_combo.setCurrentIndex(0)
    pre.compare_button.click()
    qtbot.waitUntil(lambda: getattr(pre, "last_metrics", None) is not None and not w.pool.active,
                    timeout=60_000)
    exp.export_button.click()
    qtbot.waitUntil(lambda: w.state.step_state(Step.EXPORT) == StepState.DONE and not w.pool.active,
                    timeout=60_000)
    assert "wrote" in exp.result.toPlainText()

    w.open_session(tmp_path / "sessions" / "no-maps")
    assert w.state.session_folder.name == "no-maps"
    assert w.state.maps_folder is None
    assert all(c.image is None for c in pre.compare_canvases) and pre.last_metrics is None
    assert pre.maps is None and pre.viewer.maps is None and not pre.compare_button.isEnabled()
    assert exp.result.toPlainText() == "" and not exp.export_button.isEnabled()
    assert "with-maps" not in exp.out_edit.text() and "with-maps" not in exp.maps_label.text()
    for step in (Step.RECONSTRUCT, Step.PREVIEW, Step.EXPORT):
        assert w.state.step_state(step) == StepState.NOT_STARTED, step


def test_a_reconnect_after_a_failed_connect_leaves_no_stale_marks(window, qtbot):
    w = window
    with_model(w, qtbot)
    pat, rig_panel, cap = w.panels[Step.PATTERNS], w.panels[Step.RIG], w.panels[Step.CAPTURE]
    pat.upload_button.click()
    qtbot.waitUntil(lambda: w.state.step_state(Step.PATTERNS) == StepState.DONE and not w.pool.active,
                    timeout=20_000)
    rig_panel.url_edit.setText("socket://127.0.0.1:9")
    rig_panel.connect_button.click()
    qtbot.waitUntil(lambda: w.error_box.isVisibleTo(w) and not w.pool.active, timeout=20_000)
    assert "connect the LED controller" in cap.progress.text()
    rig_panel.url_edit.setText("virtual")
    rig_panel.connect_button.click()
    qtbot.waitUntil(lambda: w.state.step_state(Step.RIG) == StepState.DONE and not w.pool.active,
                    timeout=20_000)
    qtbot.waitUntil(lambda: not w.error_box.isVisibleTo(w), timeout=5000)  # the error is resolved
    state, note = w.state.steps[Step.PATTERNS]
    assert state == StepState.ATTENTION and "upload to the device" in note  # nothing is uploaded
    assert "uploaded slots none" in rig_panel.info_text.toPlainText()
    assert "connect" not in cap.progress.text()
    assert cap.start_button.isEnabled()


def test_the_rig_status_follows_the_leds(window, qtbot):
    w = window
    rig_panel = w.panels[Step.RIG]
    rig_panel.led_spin.setValue(12)
    rig_panel.led_button.click()
    qtbot.waitUntil(lambda: "1 LED" in rig_panel.info_text.toPlainText(), timeout=10_000)
    w.show_step(Step.CAPTURE)
    w.state.client.all_off()  # what a preview, an upload or a capture does in another step
    w.show_step(Step.RIG)
    qtbot.waitUntil(lambda: "0 LEDs on" in rig_panel.info_text.toPlainText(), timeout=10_000)
    qtbot.waitUntil(lambda: not rig_panel.layout_view.values.any(), timeout=5000)  # live, every 250 ms
    rig_panel.led_button.click()
    qtbot.waitUntil(lambda: "1 LED on," in rig_panel.info_text.toPlainText(), timeout=10_000)


def test_the_calibration_age_is_refreshed_on_a_timer(window, qtbot, tmp_path, monkeypatch):
    from app.studio.panels import calibrate_panel
    from pipeline.calibration.model import Calibration

    cal = Calibration.new(window.state.rig)
    cal.albedo_scale, cal.albedo_info = 1.1, {"patch_albedo": 0.8}
    panel = window.panels[Step.CALIBRATE]
    panel.load(cal.save(tmp_path / "calibration.json"))
    age = panel.rows["albedo"][2]
    assert age.text() == "just now"
    assert panel.age_timer.isActive() and panel.age_timer.interval() <= 60_000
    later = dt.datetime.now(dt.UTC) + dt.timedelta(minutes=5, seconds=5)
    monkeypatch.setattr(calibrate_panel, "now_utc", lambda: later)
    panel.age_timer.timeout.emit()
    assert age.text() == "5 minutes ago"


def test_a_capture_that_uploads_the_patterns_marks_patterns_done(window, qtbot):
    w = window
    with_model(w, qtbot)
    state, note = w.state.steps[Step.PATTERNS]
    assert state == StepState.ATTENTION and "upload to the device" in note
    capture(w, qtbot)
    assert w.state.step_state(Step.CAPTURE) == StepState.DONE
    assert w.state.steps[Step.PATTERNS] == (StepState.DONE, "16 patterns on the device")
    # Show pattern overwrites slot 0 with another pattern: no longer the model's set
    rig_panel = w.panels[Step.RIG]
    rig_panel.pattern_spin.setValue(3)
    rig_panel.pattern_button.click()
    idle(w, qtbot)
    assert w.state.step_state(Step.PATTERNS) == StepState.ATTENTION


# -- 3. work is not forgotten on restart -----------------------------------------------------

def test_a_restart_reloads_the_default_calibration_and_the_remembered_model(qtbot, tmp_path):
    from pipeline.calibration.model import Calibration
    from pipeline.physics.rig import load_rig

    default = tmp_path / "sessions" / "calibration" / "mini" / "calibration.json"
    default.parent.mkdir(parents=True)
    cal = Calibration.new(load_rig("mini"))
    cal.albedo_scale, cal.albedo_info = 0.95, {"patch_albedo": 0.8}
    cal.save(default)
    w = make_window(qtbot, tmp_path, model="mini-16-pca")
    qtbot.waitUntil(lambda: w.state.model is not None and not w.pool.active, timeout=30_000)
    assert Path(str(w.state.model.path)).name == "mini-16-pca"
    assert w.state.calibration_path == default
    assert "albedo scale 0.9500" in w.panels[Step.CALIBRATE].rows["albedo"][1].text()
    # optional on the virtual rig: a partial calibration is not a warning there
    assert w.state.steps[Step.CALIBRATE] == (StepState.DONE, "albedo calibrated")
    w.close()


def test_calibration_is_optional_on_the_virtual_rig(window):
    assert window.state.steps[Step.CALIBRATE] == (StepState.NOT_STARTED, "optional on the virtual rig")


# -- 4. text ---------------------------------------------------------------------------------

def test_the_preview_advice_has_one_percent_sign(window):
    cap = window.panels[Step.CAPTURE]
    cap._show_preview(np.full((8, 8, 3), 1000.0, np.float32))
    assert "0.0 % saturated" in cap.progress.text()
    assert "%%" not in cap.progress.text()


# -- 5. the log dock -------------------------------------------------------------------------

def test_view_log_toggles_the_log_dock(window, qtbot):
    w = window
    action = next(a for a in w.menuBar().actions() if a.text() == "&View").menu().actions()[0]
    assert action.text() == "Log" and action.isEnabled() and action.isChecked()
    action.trigger()
    assert not w.log_dock.isVisible()
    action.trigger()
    assert w.log_dock.isVisible()
    assert w.log_dock.features() & w.log_dock.DockWidgetFeature.DockWidgetClosable


# -- 6. focus stays on the pressed button ----------------------------------------------------

def test_focus_stays_on_the_pressed_button(window, qtbot):
    w = window
    idle(w, qtbot)
    w.activateWindow()
    qtbot.waitUntil(w.isActiveWindow, timeout=5000)
    app = QApplication.instance()
    pat, cap = w.panels[Step.PATTERNS], w.panels[Step.CAPTURE]
    cap.binning.setValue(8)
    fields = (pat.train_patterns, pat.train_steps, cap.exposure_ms, cap.brackets, cap.binning)
    before = [f.text() for f in fields]
    for button, step, done in (
        (pat.load_button, Step.PATTERNS, lambda: w.state.model is not None),
        (pat.upload_button, Step.PATTERNS, lambda: w.state.step_state(Step.PATTERNS) == StepState.DONE),
        (cap.start_button, Step.CAPTURE, lambda: w.state.step_state(Step.CAPTURE) == StepState.DONE),
    ):
        w.show_step(step)
        button.setFocus()
        qtbot.waitUntil(button.hasFocus, timeout=2000)
        button.click()
        assert app.focusWidget() in (button, w.step_list), app.focusWidget()  # while it runs
        qtbot.waitUntil(lambda d=done: d() and not w.pool.active, timeout=90_000)
        qtbot.wait(50)
        assert app.focusWidget() is button, app.focusWidget()  # given back when it is enabled
        qtbot.keyClicks(app.focusWidget(), "7")  # typing after the job changes no setting
    assert not isinstance(app.focusWidget(), QAbstractSpinBox | QLineEdit | QComboBox)
    assert [f.text() for f in fields] == before


# -- 7. a missing port -----------------------------------------------------------------------

def test_a_missing_port_is_said_once_as_a_missing_port(window, qtbot):
    w = window
    rig_panel = w.panels[Step.RIG]
    port = "/dev/ttyLumistageNoSuchPort0"
    rig_panel.url_edit.setText(port)
    with qtbot.waitSignal(w.sink.reported, timeout=20_000) as blocker:
        rig_panel.connect_button.click()
    message = blocker.args[0].message
    assert message == f"cannot open the LED controller at {port}: the port does not exist"
    qtbot.waitUntil(lambda: not w.pool.active, timeout=10_000)
    assert w.state.steps[Step.RIG] == (StepState.ATTENTION, "the port does not exist")
    assert message in w.error_label.text()
    # one place on screen: not repeated in the status bar or the Rig panel's INFO box
    assert message not in w.statusBar().currentMessage()
    assert "does not exist" not in rig_panel.info_text.toPlainText()


# -- 8. lumistage open MAPS, for artists -----------------------------------------------------

def test_open_maps_shows_the_artist_only_preview_and_export(qtbot, tmp_path):
    from app.studio.application import open_window
    from pipeline.acquisition.samples import builtin_sample
    from pipeline.maps.svbrdf import save_maps

    folder = save_maps(builtin_sample("leather", 16), tmp_path / "fabric")
    w = open_window(str(folder), install_hooks=False)
    qtbot.addWidget(w)
    qtbot.waitUntil(lambda: w.state.step_state(Step.PREVIEW) == StepState.DONE, timeout=10_000)
    idle(w, qtbot)
    hidden = [w.step_list.isRowHidden(i) for i in range(7)]
    assert hidden == [True] * 5 + [False, False]
    assert w.current_step() == Step.PREVIEW
    assert w.state.rig is None and w.state.client is None
    assert all(w.state.step_state(s) == StepState.NOT_STARTED for s in (Step.RIG, Step.CALIBRATE))
    assert "none yet" not in w.session_label.text() and "fabric" in w.session_label.text()
    app = QApplication.instance()
    shown = w.windowTitle()  # what the platform shows: the title, then the application's name
    if app.applicationDisplayName() and not shown.endswith(app.applicationDisplayName()):
        shown = f"{shown} — {app.applicationDisplayName()}" if shown else app.applicationDisplayName()
    assert shown.count("Lumistage studio") <= 1 and "fabric" in shown
    w.all_steps_action.trigger()
    assert not any(w.step_list.isRowHidden(i) for i in range(7))
    w.close()


def test_open_maps_says_in_the_window_that_a_folder_does_not_exist(qtbot, tmp_path):
    from app.studio.application import open_window

    missing = tmp_path / "no-such-maps"
    w = open_window(str(missing), install_hooks=False)
    qtbot.addWidget(w)
    qtbot.waitUntil(lambda: w.error_box.isVisibleTo(w), timeout=10_000)
    assert f"{missing}: the folder does not exist" in w.error_label.text()
    assert "maps.json" not in w.error_label.text()
    assert w.state.steps[Step.PREVIEW] == (StepState.ATTENTION, "the folder does not exist")
    idle(w, qtbot)
    w.close()
