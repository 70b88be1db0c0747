"""The Calibrate step's LED geometry page: which target to place, what is being photographed,
and the result (position residuals, Ψ curves, tilts, LEDs left at nominal values).

The job (``calibration_jobs.led_geometry_job``) runs on a worker and yields one ``LedProgress``
per photograph: the mirror at each of its poses first (positions by triangulation), then the
diffuse patch (normal, RGB power, Ψ). The result is a calibrated rig file beside the rig's
calibration.json; **Use calibrated rig** asks the Rig step to switch to it (and reconnect).
"""

from __future__ import annotations

import html
import logging
import shutil
from pathlib import Path

import numpy as np
from PySide6.QtWidgets import (
    QFileDialog,
    QFormLayout,
    QHBoxLayout,
    QHeaderView,
    QLabel,
    QLineEdit,
    QPushButton,
    QSpinBox,
    QTableWidget,
    QTableWidgetItem,
    QTabWidget,
    QVBoxLayout,
    QWidget,
)

from app.studio.panels.base import ProgressWithEta
from app.studio.session_state import StepState

log = logging.getLogger("lumistage.studio.calibrate")

TARGETS = (  # (stage, what to place, the details in its tooltip)
    ("mirror", "① Flat mirror at each of its poses → positions",
     "A 120 × 120 mm front-surface mirror on the tilt stage above the sample, at each of its poses: "
     "every LED is photographed alone in it, and its mirror image's rays, reflected, meet at the LED "
     "(triangulation)"),
    ("patch", "② Diffuse patch on the sample plane → normal, power, Ψ",
     "The diffuse patch (albedo 0.8) flat on the sample plane: every LED is photographed alone on it, "
     "and its tilt, RGB power and Ψ = cos^k are fitted to the patch's shading"),
)
COLUMNS = ("LED", "board", "poses", "line RMS mm", "moved mm", "tilt °", "Ψ exponent k", "cos θ seen",
           "power ×", "error mm", "error °", "Ψ error %", "kept nominal")


def _num(value: float | None, fmt: str) -> str:
    return "—" if value is None else format(value, fmt)


class LedGeometryView(QWidget):
    """Run, watch and use an LED geometry calibration; ``panel`` is the Calibrate step."""

    def __init__(self, panel, parent: QWidget | None = None) -> None:
        super().__init__(parent)
        self.panel = panel
        self.ctx = panel.ctx
        self.state = panel.state
        self.result = None
        self.worker = None
        self.nominal_source: str | None = None  # the rig to go back to after using a calibrated one
        self._stage = ""

        self.virtual_note = QLabel("")
        self.virtual_note.setWordWrap(True)
        self.target_labels = {}
        targets = QVBoxLayout()
        targets.setSpacing(2)
        for key, text, tip in TARGETS:
            label = QLabel(text)
            label.setWordWrap(True)
            label.setToolTip(tip)
            targets.addWidget(label)
            self.target_labels[key] = label
        self.every_spin = QSpinBox()
        self.every_spin.setRange(1, 10000)
        self.every_spin.setToolTip("Calibrate every N-th LED (1: all; the virtual rig defaults to a small "
                                   "subset so the run takes well under a minute)")
        self.true_edit = QLineEdit()
        self.true_edit.setToolTip("The rig the virtual devices really have: perturbed:SEED (the nominal rig, "
                                  "LEDs moved 1-2 mm, tilted 1.5-2.5°, Ψ = cos^k) or a rig file")
        self.count_label = QLabel("")
        form = QFormLayout()
        every_row = QHBoxLayout()
        every_row.addWidget(self.every_spin)
        every_row.addWidget(self.count_label, 1)
        form.addRow("every N-th LED", every_row)
        form.addRow("true rig", self.true_edit)
        self.run_button = QPushButton("Run LED geometry")
        self.run_button.setToolTip("Photograph the mirror at its poses, then the diffuse patch, one LED at a "
                                   "time, and fit positions, normals, power and Ψ")
        self.cancel_button = QPushButton("Cancel")
        self.cancel_button.setToolTip("Stop after the current photograph; nothing is written")
        self.cancel_button.setEnabled(False)
        buttons = QHBoxLayout()
        buttons.addWidget(self.run_button)
        buttons.addWidget(self.cancel_button)
        buttons.addStretch(1)
        self.progress = ProgressWithEta()
        self.now_label = QLabel("")
        self.now_label.setWordWrap(True)
        self.summary = QLabel("no LED geometry calibration run yet")
        self.summary.setWordWrap(True)
        left = QVBoxLayout()
        left.addWidget(self.virtual_note)
        left.addLayout(targets)
        left.addLayout(form)
        left.addLayout(buttons)
        left.addWidget(self.progress)
        left.addWidget(self.now_label)
        left.addWidget(self.summary)
        left.addStretch(1)

        from widgets.psi_plot import PsiPlot

        self.psi_plot = PsiPlot()
        self.table = QTableWidget(0, len(COLUMNS))
        self.table.setHorizontalHeaderLabels(list(COLUMNS))
        self.table.verticalHeader().setVisible(False)
        self.table.verticalHeader().setSectionResizeMode(QHeaderView.ResizeMode.ResizeToContents)
        self.table.horizontalHeader().setSectionResizeMode(QHeaderView.ResizeMode.ResizeToContents)
        self.table.setToolTip("Per LED: mirror poses that showed it, triangulation line RMS, how far it "
                              "moved and tilted from its nominal values, Ψ = cos^k over the cosines seen, "
                              "power against nominal; on the virtual rig the errors against the true rig")
        self.results = QTabWidget()
        self.results.addTab(self.psi_plot, "Ψ curves")
        self.results.addTab(self.table, "per LED")
        self.save_button = QPushButton("Save rig file…")
        self.save_button.setToolTip("Copy the calibrated rig file (rig-file version 2) where you choose")
        self.use_button = QPushButton("Use calibrated rig")
        self.use_button.setToolTip("Switch the Rig step to the calibrated rig and reconnect (a model is "
                                   "trained for one rig: the calibrated rig needs its own)")
        self.nominal_button = QPushButton("Use nominal rig")
        self.nominal_button.setToolTip("Switch back to the rig the calibration started from")
        for b in (self.save_button, self.use_button, self.nominal_button):
            b.setEnabled(False)
        use_row = QHBoxLayout()
        use_row.addWidget(self.save_button)
        use_row.addWidget(self.use_button)
        use_row.addWidget(self.nominal_button)
        use_row.addStretch(1)
        right = QVBoxLayout()
        right.addWidget(self.results, 1)
        right.addLayout(use_row)

        top = QHBoxLayout(self)
        top.setContentsMargins(0, 0, 0, 0)
        top.addLayout(left, 1)
        top.addLayout(right, 1)

        self.run_button.clicked.connect(self.run)
        self.cancel_button.clicked.connect(self.cancel)
        self.save_button.clicked.connect(self._save_dialog)
        self.use_button.clicked.connect(self.use_calibrated)
        self.nominal_button.clicked.connect(self.use_nominal)
        self.every_spin.valueChanged.connect(lambda _v: self._count())
        self.state.rig_changed.connect(lambda _r: self._follow())
        self.state.device_changed.connect(lambda _c: self._follow())
        self._defaults()
        self._now("")
        self._follow()
        self._highlight("")

    # -- settings ----------------------------------------------------------------------
    def _defaults(self) -> None:
        from app.studio import calibration_jobs as jobs

        self.every_spin.setValue(max(1, self.ctx.settings.get("led_geometry_every")))
        self.true_edit.setText(self.ctx.settings.get("led_geometry_true_rig") or jobs.LED_TRUE_RIG)

    def _count(self) -> None:
        rig = self.state.rig
        if rig is None:
            self.count_label.setText("")
            return
        n = len(range(0, rig.num_leds, self.every_spin.value()))
        self.count_label.setText(f"{n} of {rig.num_leds} LEDs")

    def _follow(self) -> None:
        """What can be run now: the virtual rig photographs its own targets; a real rig cannot yet."""
        st = self.state
        virtual = st.virtual is not None
        busy = self.worker is not None and not self.worker.done.is_set()
        self.run_button.setEnabled(virtual and st.rig is not None and not busy)
        self.true_edit.setEnabled(virtual and not busy)
        self.every_spin.setEnabled(not busy)
        if st.client is None:
            self.virtual_note.setText("Connect to the virtual rig (step 1) to run LED geometry calibration.")
        elif virtual:
            self.virtual_note.setText("<b>Virtual rig</b>: it places the targets itself; its LEDs sit where "
                                      "the <i>true rig</i> below puts them.")
        else:
            self.virtual_note.setText("A real rig's mirror stage is not wired in yet: LED geometry runs on "
                                      "the virtual rig (or <code>lumistage calibrate led-geometry "
                                      "--virtual</code>).")
        self._count()
        from app.studio.rig_kind import is_calibrated

        self.nominal_button.setEnabled(bool(self.nominal_source) and is_calibrated(st.rig) and not busy)
        has = self.result is not None and not busy
        self.save_button.setEnabled(has)
        in_use = has and st.rig is not None and Path(st.rig.path) == Path(self.result.rig_path)
        self.use_button.setEnabled(has and not in_use)

    def _now(self, text: str) -> None:
        self.now_label.setText(text)
        self.now_label.setVisible(bool(text))  # an empty line would take the summary's room

    def _highlight(self, stage: str) -> None:
        for key, label in self.target_labels.items():
            label.setStyleSheet("QLabel { background: #1d4f7a; color: white; padding: 3px; }"
                                if key == stage else "")

    # -- run ---------------------------------------------------------------------------
    def run(self) -> None:
        from app.studio import calibration_jobs as jobs
        from app.studio.errors import ErrorReport

        st = self.state
        if st.rig is None or st.virtual is None or st.client is None:
            self.ctx.sink.report_message(ErrorReport("LED geometry",
                                                     "connect to the virtual rig first (step 1)"))
            return
        every, true_text = self.every_spin.value(), self.true_edit.text().strip() or jobs.LED_TRUE_RIG
        self.ctx.settings.set("led_geometry_every", every)
        self.ctx.settings.set("led_geometry_true_rig", true_text)
        self.nominal_source = str(self.ctx.settings.get("rig") or st.rig.path)
        cal_dir = self.panel.calibration_file().parent
        self.progress.begin(1, "LED geometry")
        self._now("")
        if self.result is None:
            self.summary.setText("")
        self._stage = ""
        self.panel.mark(StepState.RUNNING, "calibrating LED geometry")
        self.worker = self.ctx.run(
            "calibrate led geometry", jobs.led_geometry_job, st.rig, st.client, st.virtual, cal_dir, every,
            true_text, on_yield=self._progress, on_return=self._done,
            on_error=lambda _e: self._ended("LED geometry calibration failed — see the message above"),
            on_cancel=lambda: self._ended("LED geometry calibration cancelled; nothing was written"),
            on_finish=self._finished, context="LED geometry calibration")
        self.cancel_button.setEnabled(True)
        self._follow()

    def cancel(self) -> None:
        if self.worker is not None:
            self.worker.cancel()

    def _progress(self, p) -> None:
        if not hasattr(p, "stage"):
            return
        if p.stage != self._stage:
            self._stage = p.stage
            self.progress.begin(p.total, p.stage)
            self._highlight(p.stage)
        if p.stage == "mirror":
            where = f"mirror at pose {p.pose + 1} of {p.poses}"
            text = f"{where}: LED {p.led} ({p.detail})"
        else:
            where = "diffuse patch"
            text = f"diffuse patch: LED {p.led} ({p.done} of {p.total} LEDs)"
        self.progress.report(p.done, p.total, where)
        self._now(f"photographing: {text}")

    def _ended(self, text: str) -> None:
        self.progress.end(text)
        self._now("")
        self._highlight("")
        self.panel.mark(StepState.ATTENTION, text.split(" — ")[0].split(";")[0])

    def _finished(self) -> None:
        self.cancel_button.setEnabled(False)
        self.worker = None
        self._follow()
        self._highlight("")

    def _done(self, result) -> None:
        self.result = result
        n = len(result.calibration.fits)
        self.progress.end(f"{n} LEDs calibrated in {result.seconds:.0f} s; rig file written")
        self._now("")
        self._highlight("")
        log.info("LED geometry: %d LEDs calibrated, written to %s", n, result.rig_path)
        self.show_result(result)
        self.panel.led_geometry_done(result)

    # -- the result --------------------------------------------------------------------
    def show_result(self, result) -> None:
        self.summary.setText(summary_html(result))
        self.summary.setToolTip(str(result.rig_path))
        self.psi_plot.set_curves(result.curves)
        self.table.setRowCount(len(result.rows))
        for i, row in enumerate(result.rows):
            cos = "—" if row.cos_range is None else f"{row.cos_range[0]:.2f}–{row.cos_range[1]:.2f}"
            cells = (str(row.led), row.board, str(row.poses_seen), _num(row.line_rms_mm, ".4f"),
                     f"{row.moved_mm:.3f}", f"{row.tilt_deg:.2f}", _num(row.exponent, ".3f"), cos,
                     _num(row.power_ratio, ".3f"), _num(row.position_error_mm, ".3f"),
                     _num(row.normal_error_deg, ".3f"),
                     _num(None if row.profile_error_rel is None else 100 * row.profile_error_rel, ".2f"),
                     row.kept_nominal or "")
            for j, text in enumerate(cells):
                self.table.setItem(i, j, QTableWidgetItem(text))

    def _save_dialog(self) -> None:
        if self.result is None:
            return
        path, _ = QFileDialog.getSaveFileName(self, "Save the calibrated rig file",
                                              str(self.result.rig_path), "Rig files (*.json)")
        if path:
            self.save_rig(Path(path))

    def save_rig(self, path: Path) -> Path:
        """Copy the calibrated rig file to ``path``; it is then what **Use calibrated rig** loads."""
        if Path(path).resolve() != self.result.rig_path.resolve():
            shutil.copyfile(self.result.rig_path, path)
        self.result.rig_path = Path(path)
        log.info("calibrated rig saved to %s", path)
        self.summary.setText(summary_html(self.result))
        self.summary.setToolTip(str(path))
        self._follow()
        return Path(path)

    def use_calibrated(self) -> None:
        if self.result is None:
            return
        self.panel.warn_about_model(self.result.rig_path)
        self.state.request_rig(str(self.result.rig_path))

    def use_nominal(self) -> None:
        if self.nominal_source:
            self.state.request_rig(self.nominal_source)


def summary_html(result) -> str:
    """The run's figures in four lines: LEDs and those kept nominal, residuals and tilts, errors
    against the true rig (virtual rig), the rig file."""
    cal, rows = result.calibration, result.rows
    fitted = [r for r in rows if r.exponent is not None]
    kept = sorted(cal.unresolved)
    kept_text = "none" if not kept else ", ".join(f"LED {k}" for k in kept[:6]) + (
        f" and {len(kept) - 6} more" if len(kept) > 6 else "") + " (why: per LED)"
    lines = [f"<b>{len(fitted)} of {result.nominal.num_leds} LEDs</b> in {result.seconds:.0f} s; left at "
             f"nominal values: {kept_text}"]
    rms = [r.line_rms_mm for r in fitted if r.line_rms_mm is not None]
    if rms:
        tilt = [r.tilt_deg for r in fitted]
        lines.append(f"line RMS median {np.median(rms):.4f} mm (max {np.max(rms):.4f}); tilt from nominal "
                     f"median {np.median(tilt):.2f}° (max {np.max(tilt):.2f}°)")
    fig = result.figures
    if fig and fitted:
        nom = fig["nominal"]
        lines.append(
            f"against the true rig <code>{html.escape(result.true_rig_text)}</code>, median (nominal rig): "
            "position "
            f"{fig['position_error_mm']['median']:.3f} mm ({nom['position_error_mm']['median']:.2f}), "
            f"normal {fig['normal_error_deg']['median']:.3f}° ({nom['normal_error_deg']['median']:.2f}), "
            f"Ψ {100 * fig['profile_error_rel']['median']:.2f} % "
            f"({100 * nom['profile_error_rel']['median']:.0f} %), "
            f"power {100 * fig['power_error_rel']['median']:.2f} %")
    lines.append(f"rig file {html.escape(Path(result.rig_path).name)} (hash {result.rig_hash[:12]})")
    return "<br>".join(lines)
