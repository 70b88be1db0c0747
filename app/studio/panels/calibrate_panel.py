"""Step 2, Calibrate: run each calibration of the acquisition pipeline, show results and age.

Camera (ChArUco views), colour (ColorChecker, 3x3 matrix), albedo scale (diffuse patch) and
per-LED power (one LED at a time). Results live in ``calibration.json`` (format
``lumistage-calibration``), read through ``pipeline.calibration``; reconstruction applies it.
Calibration is optional on the virtual rig: without it the rig file's nominal values are used.
"""

from __future__ import annotations

import datetime as dt
import logging
from pathlib import Path

from PySide6.QtWidgets import (
    QFileDialog,
    QGridLayout,
    QGroupBox,
    QHBoxLayout,
    QLabel,
    QPlainTextEdit,
    QPushButton,
)

from app.studio.panels.base import Panel
from app.studio.parts import has_part
from app.studio.session_state import Step, StepState

log = logging.getLogger("lumistage.studio.calibrate")

KINDS = (
    ("camera", "Camera", "intrinsics and pose from ChArUco views: the pixel-to-sample-plane mapping"),
    ("color", "Colour", "3x3 colour correction from a ColorChecker (24 patches)"),
    ("albedo", "Albedo scale", "absolute albedo from a diffuse patch of known albedo"),
    ("leds", "LED power", "per-LED power from one-light-at-a-time images of the diffuse patch"),
)


def age_text(when: dt.datetime | None) -> str:
    if when is None:
        return "never"
    seconds = (dt.datetime.now(dt.UTC) - when).total_seconds()
    if seconds < 120:
        return "just now"
    if seconds < 7200:
        return f"{int(seconds // 60)} minutes ago"
    if seconds < 172800:
        return f"{int(seconds // 3600)} hours ago"
    return f"{int(seconds // 86400)} days ago"


class CalibratePanel(Panel):
    step = Step.CALIBRATE
    title = "2. Calibrate"
    help_text = ("Calibrate the camera, colour, albedo scale and LED power. Each result is kept in "
                 "<code>calibration.json</code> with its date. On the virtual rig calibration is "
                 "optional: without one the rig file's nominal values are used.")

    def __init__(self, ctx, parent=None) -> None:
        super().__init__(ctx, parent)
        self.calibration = None
        self.load_button = QPushButton("Load calibration.json…")
        self.load_button.setToolTip("Use an existing calibration for the next captures")
        self.path_label = QLabel("no calibration loaded")
        self.rows: dict[str, tuple[QPushButton, QLabel, QLabel]] = {}
        box = QGroupBox("Calibrations")
        grid = QGridLayout(box)
        for r, (kind, name, what) in enumerate(KINDS):
            run = QPushButton(f"Run {name.lower()}")
            run.setToolTip(what)
            result = QLabel("—")
            result.setWordWrap(True)
            age = QLabel("never")
            grid.addWidget(QLabel(f"<b>{name}</b><br><small>{what}</small>"), r, 0)
            grid.addWidget(run, r, 1)
            grid.addWidget(result, r, 2)
            grid.addWidget(age, r, 3)
            grid.setColumnStretch(2, 1)
            run.clicked.connect(lambda _c=False, k=kind: self.run_calibration(k))
            self.rows[kind] = (run, result, age)
        self.details = QPlainTextEdit()
        self.details.setReadOnly(True)
        self.details.setPlaceholderText("the loaded calibration's contents")
        r = QHBoxLayout()
        r.addWidget(self.load_button)
        r.addWidget(self.path_label, 1)
        self.body.addLayout(r)
        self.body.addWidget(box)
        self.body.addWidget(self.details, 1)
        self.load_button.clicked.connect(self._browse)
        self._check_available()

    def _check_available(self) -> None:
        if not has_part("pipeline.calibration") or not any(
                has_part(f"pipeline.calibration.{m}") for m in ("model", "run", "camera")):
            self.show_notice("Calibration is not available in this build: pipeline.calibration is "
                             "missing. Captures use the rig file's nominal camera, colour and LED power.",
                             "missing")
            for run, _r, _a in self.rows.values():
                run.setEnabled(False)
            self.load_button.setEnabled(False)
            self.mark(StepState.NOT_STARTED, "not available in this build")

    def _browse(self) -> None:
        path, _ = QFileDialog.getOpenFileName(self, "calibration.json", "", "Calibration (*.json)")
        if path:
            self.load(Path(path))

    def load(self, path: Path) -> None:
        from app.studio.parts import need_attr

        try:
            cal = need_attr("pipeline.calibration.model", "Calibration", "Calibration").load(path)
        except Exception as exc:
            self.ctx.sink.report(exc, "Loading the calibration")
            return
        self.calibration = cal
        self.state.set_calibration(path)
        self.path_label.setText(str(path))
        self.details.setPlainText(Path(path).read_text(encoding="utf-8")[:20000])
        self.mark(StepState.DONE, Path(path).name)

    def run_calibration(self, kind: str) -> None:
        from app.studio.errors import ErrorReport

        self.ctx.sink.report_message(ErrorReport(
            "Calibrate", f"running the {kind} calibration from the studio is not available in this build"))
