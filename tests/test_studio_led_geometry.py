"""The Calibrate step's LED geometry calibration (issue 16): run from the panel on a few LEDs of the
virtual rig (true rig perturbed:0), its figures, the rig indicator switching to calibrated, and the
clear message when a model of the nominal rig meets the calibrated rig."""

from __future__ import annotations

import html
from pathlib import Path

import pytest
from PySide6.QtCore import QSize

from app.studio.layout_check import text_problems, window_problems
from app.studio.session_state import Step, StepState

LAPTOP = QSize(1024, 700)


@pytest.fixture(autouse=True)
def fresh_settings(tmp_path, monkeypatch):
    monkeypatch.setenv("LUMISTAGE_SETTINGS", str(tmp_path / "settings.ini"))
    monkeypatch.setenv("LUMISTAGE_LOG_DIR", str(tmp_path / "logs"))


@pytest.fixture
def window(studio_window):
    return studio_window(LAPTOP)


def plain(label) -> str:
    """A rich-text label's text as read: entities decoded, the paths' break points dropped."""
    return html.unescape(label.text()).replace("\u200b", "")


def _connected(w, per_led: bool) -> bool:
    rig = w.state.rig
    return (rig is not None and rig.summary()["per_led"] == per_led and w.state.client is not None
            and w.state.step_state(Step.RIG) == StepState.DONE)


def test_led_geometry_runs_from_the_panel_shows_figures_and_switches_the_rig(window, qtbot, tmp_path):
    from pipeline.physics.rig import load_rig

    w = window
    panel = w.panels[Step.CALIBRATE]
    view = panel.led_geometry
    # the virtual rig's defaults: a small subset and a perturbed true rig, said in the panel
    assert view.every_spin.value() == 40 and view.true_edit.text() == "perturbed:0"
    assert "16 of 640 LEDs" in view.count_label.text()
    assert "Virtual rig" in view.virtual_note.text()
    assert "nominal" in panel.rig_label.text() and "calibrated" not in panel.rig_label.text()
    assert "nominal" in w.panels[Step.RIG].rig_label.text()
    w.panels[Step.PATTERNS].load("mini-16")
    qtbot.waitUntil(lambda: w.state.model is not None and not w.pool.active, timeout=30_000)

    view.every_spin.setValue(160)  # 4 LEDs: a few seconds
    w.show_step(Step.CALIBRATE)
    panel.tabs.setCurrentWidget(view)
    seen = []
    view.run()
    assert w.state.step_state(Step.CALIBRATE) == StepState.RUNNING
    assert not view.run_button.isEnabled() and view.cancel_button.isEnabled()
    qtbot.waitUntil(lambda: view.worker is None, timeout=120_000)
    seen.append(view.progress.message())
    assert view.result is not None, w.error_label.text()
    result = view.result
    # what was photographed: every mirror pose's LEDs, then the patch per LED
    assert "4 LEDs calibrated" in view.progress.message()
    assert result.calibration.leds.tolist() == [0, 160, 320, 480]
    # the figures: residuals, errors against the true rig, Ψ curves, tilts, LEDs kept nominal
    summary = view.summary.text()
    assert "4 of 640 LEDs" in summary and "line RMS median" in summary and "tilt from nominal" in summary
    assert "against the true rig" in summary and "left at nominal values: none" in summary
    assert result.figures["position_error_mm"]["median"] < 0.3
    assert result.figures["nominal"]["position_error_mm"]["median"] > 1.0  # the true rig really differs
    assert view.table.rowCount() == 4
    assert [view.table.item(i, 0).text() for i in range(4)] == ["0", "160", "320", "480"]
    assert all(float(view.table.item(i, 5).text()) > 1.0 for i in range(4))  # tilted 1.5-2.5° from nominal
    assert len(view.psi_plot.items) >= 4 * 3  # fitted, true and nominal per LED
    assert "LED&nbsp;0 " in view.psi_plot.key.text() and "dotted true" in view.psi_plot.key.text()
    for curve in result.curves:
        assert abs(curve.fitted - curve.true).max() < 0.05  # Ψ recovered over the cosines seen
    assert w.state.step_state(Step.CALIBRATE) == StepState.DONE
    assert "LED geometry measured" in w.state.steps[Step.CALIBRATE][1]
    # the rig file: version 2, its own hash, beside the rig's calibration.json
    rig_file = result.rig_path
    assert rig_file == panel.calibration_file().parent / "mini-calibrated.json"
    calibrated = load_rig(rig_file)
    assert calibrated.summary()["per_led"] and calibrated.hash != w.state.rig.hash
    assert calibrated.hash == result.rig_hash
    # the loaded model of the nominal rig: said before the rig is used
    assert (f"mini-16 was trained for the nominal rig 'mini'; a calibrated rig needs a model trained for "
            f"it: lumistage train --rig {rig_file} --out RUN") in plain(panel.notice)
    # the LED geometry page fits a laptop screen with its result shown, on both result tabs
    for tab in range(2):
        view.results.setCurrentIndex(tab)
        qtbot.wait(30)
        assert window_problems(w, LAPTOP) + text_problems(w, "Calibrate") == []

    saved = view.save_rig(tmp_path / "my-rig.json")
    assert load_rig(saved).hash == result.rig_hash
    view.use_calibrated()
    qtbot.waitUntil(lambda: _connected(w, per_led=True), timeout=20_000)
    # the rig indicator, in both steps, and the step list
    assert "calibrated" in panel.rig_label.text() and "mini-calibrated" in panel.rig_label.text()
    assert "calibrated" in w.panels[Step.RIG].rig_label.text()
    assert "calibrated rig in use" in w.state.steps[Step.CALIBRATE][1]
    assert Path(w.state.rig.path) == saved
    assert not view.use_button.isEnabled() and view.nominal_button.isEnabled()
    # the nominal model is refused with the clear message, not a failure later
    patterns = w.panels[Step.PATTERNS]
    assert w.state.model is None
    note = plain(patterns.notice)
    assert "this model was trained for the nominal rig 'mini'" in note
    assert f"a calibrated rig needs a model trained for it: lumistage train --rig {saved}" in note
    assert w.state.steps[Step.PATTERNS] == (StepState.ATTENTION, "the model is for the nominal rig — "
                                            "train one for the calibrated rig")
    patterns.load("mini-16")
    qtbot.waitUntil(lambda: w.error_box.isVisibleTo(w), timeout=30_000)
    assert "a calibrated rig needs a model trained for it" in w.error_label.text()
    assert w.state.model is None
    # and back to the nominal rig
    view.use_nominal()
    qtbot.waitUntil(lambda: _connected(w, per_led=False), timeout=20_000)
    assert "nominal" in panel.rig_label.text() and not panel.notice.isVisibleTo(w)
    qtbot.waitUntil(lambda: not w.pool.active, timeout=30_000)


def test_led_geometry_cancels_between_photographs_and_writes_nothing(window, qtbot):
    w = window
    panel = w.panels[Step.CALIBRATE]
    view = panel.led_geometry
    view.every_spin.setValue(1)  # every LED: minutes, unless cancelled
    view.run()
    qtbot.waitUntil(lambda: view._stage == "mirror" and view.progress.value() >= 3, timeout=60_000)
    assert "photographing: mirror at pose" in view.now_label.text()
    assert view.target_labels["mirror"].styleSheet()  # the target in use is highlighted
    view.cancel()
    qtbot.waitUntil(lambda: view.worker is None, timeout=30_000)
    assert view.result is None
    assert "cancelled" in view.progress.message()
    assert w.state.step_state(Step.CALIBRATE) == StepState.ATTENTION
    assert not (panel.calibration_file().parent / "mini-calibrated.json").exists()
    assert w.state.virtual.controller.led_state().max() == 0  # the LEDs were switched off
    assert view.run_button.isEnabled()


def test_the_job_refuses_a_real_rig_clearly():
    from app.studio.calibration_jobs import led_geometry_job
    from pipeline.errors import LumistageError
    from pipeline.physics.rig import load_rig

    gen = led_geometry_job(None, load_rig("mini"), object(), None, Path("."))
    with pytest.raises(LumistageError, match="virtual rig only: a real rig's mirror stage"):
        next(gen)
