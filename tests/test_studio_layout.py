"""The studio on a laptop screen (issue 18, defect 4): at 1024 x 700 no text is cut off (measured
with Qt's font metrics, app/studio/layout_check.py), progress bars show two-line messages whole,
and nothing widens the window by itself; ``lumistage open`` on a bad folder says so in the window."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from PySide6.QtCore import QSize
from PySide6.QtWidgets import QLabel, QVBoxLayout, QWidget

from app.studio.layout_check import text_problems, window_problems
from app.studio.session_state import STEPS, Step, StepState

LAPTOP = QSize(1024, 700)


@pytest.fixture(autouse=True)
def fresh_settings(tmp_path, monkeypatch):
    monkeypatch.setenv("LUMISTAGE_SETTINGS", str(tmp_path / "settings.ini"))
    monkeypatch.setenv("LUMISTAGE_LOG_DIR", str(tmp_path / "logs"))


def laptop_problems(w, qtbot) -> list[str]:
    w.resize(LAPTOP)
    problems = []
    for step in STEPS:
        w.show_step(step)
        qtbot.wait(30)
        problems += window_problems(w, LAPTOP) + text_problems(w, step.value)
        tabs = getattr(w.panels[step], "tabs", None)  # Calibrate: files and LED geometry
        for i in range(1, tabs.count() if tabs is not None else 0):
            tabs.setCurrentIndex(i)
            qtbot.wait(30)
            problems += window_problems(w, LAPTOP) + text_problems(w, f"{step.value} {tabs.tabText(i)}")
        if tabs is not None:
            tabs.setCurrentIndex(0)
    return problems


def test_the_check_finds_a_cut_off_label_and_a_clipped_progress_message(qtbot):
    from app.studio.panels.base import ProgressWithEta

    host = QWidget()
    qtbot.addWidget(host)
    layout = QVBoxLayout(host)
    label = QLabel("Start capture and a few more words")
    label.setMinimumWidth(10)
    layout.addWidget(label)
    bar = ProgressWithEta()
    layout.addWidget(bar)
    host.show()
    host.resize(300, 200)
    label.setFixedWidth(60)  # as a squeezed layout would leave it
    bar.end("a long message that takes two lines or more in a bar this narrow, word after word")
    bar.setFixedHeight(20)
    qtbot.wait(20)
    problems = text_problems(host)
    assert any("label 'Start capture" in p for p in problems)
    assert any("progress 'a long message" in p for p in problems)
    bar.setMinimumHeight(0)
    bar.setMaximumHeight(10000)
    label.setMinimumWidth(0)
    label.setMaximumWidth(10000)
    qtbot.wait(20)
    host.resize(600, 200)
    qtbot.wait(20)
    assert text_problems(host) == []  # given room, the bar grows to the lines it needs


def test_every_step_fits_a_1024_by_700_window_with_a_model_and_a_long_session_path(qtbot, tmp_path,
                                                                                    studio_window):
    w = studio_window(LAPTOP)
    w.panels[Step.PATTERNS].load("mini-16")
    qtbot.waitUntil(lambda: w.state.model is not None and not w.pool.active, timeout=30_000)
    assert w.width() == 1024  # loading a model does not widen the window
    long = tmp_path / ("a-rather-long-folder-name-for-sessions-of-the-lab-" * 3) / "session-001"
    w.state.set_session(long)
    stack = w.panels[Step.CAPTURE].stack
    stack.set_items([(f"pattern {i + 1}", np.full((51, 64, 3), 0.25 * i, np.float32)) for i in range(16)])
    stack._hover(50, 63)  # the read-out under the mouse, as long as it gets
    w.panels[Step.CAPTURE].progress.end("preview at 10 ms: max 4095 of 4095 counts, 12.5 % saturated — "
                                        "shorten the exposure (capture meters its own exposure)")
    qtbot.wait(50)
    assert laptop_problems(w, qtbot) == []
    w.close()


def test_open_on_a_folder_that_is_not_maps_says_so_in_the_window(qtbot, tmp_path):
    from app.studio.application import open_window

    w = open_window(str(tmp_path), install_hooks=False)
    qtbot.addWidget(w)
    qtbot.waitUntil(lambda: w.error_box.isVisibleTo(w), timeout=10_000)
    assert f"{tmp_path}: not a Lumistage maps folder (no maps.json)" in w.error_label.text()
    assert w.state.step_state(Step.PREVIEW) == StepState.ATTENTION
    qtbot.waitUntil(lambda: not w.pool.active, timeout=30_000)
    w.close()
    assert Path(tmp_path).exists()
