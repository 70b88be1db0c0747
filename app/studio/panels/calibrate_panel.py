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

from PySide6.QtCore import QTimer
from PySide6.QtWidgets import (
    QFileDialog,
    QGridLayout,
    QGroupBox,
    QHBoxLayout,
    QLabel,
    QPlainTextEdit,
    QPushButton,
    QTabWidget,
    QVBoxLayout,
    QWidget,
)

from app.studio.panels.base import Panel, ProgressWithEta
from app.studio.parts import has_part
from app.studio.rig_kind import is_calibrated, rig_kind_html
from app.studio.session_state import Step, StepState
from app.studio.wrapping import breakable, breakable_html

log = logging.getLogger("lumistage.studio.calibrate")

KINDS = (
    ("camera", "Camera", "intrinsics and pose from ChArUco views: the pixel-to-sample-plane mapping"),
    ("color", "Colour", "3x3 colour correction from a ColorChecker (24 patches)"),
    ("albedo", "Albedo scale", "absolute albedo from a diffuse patch of known albedo"),
    ("leds", "LED power", "per-LED power from one-light-at-a-time images of the diffuse patch"),
)


AGE_REFRESH_MS = 30_000  # ages are in minutes and hours: a refresh every half minute keeps them true


def now_utc() -> dt.datetime:
    return dt.datetime.now(dt.UTC)


def age_text(when: dt.datetime | None, now: dt.datetime | None = None) -> str:
    if when is None:
        return "never"
    seconds = ((now or now_utc()) - when).total_seconds()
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
    help_text = ("Camera, colour, albedo scale, LED power, in this order, into "
                 "<code>calibration.json</code>; <b>LED geometry</b> measures each LED into a calibrated "
                 "rig file. Optional on the virtual rig (nominal values otherwise).")

    def __init__(self, ctx, parent=None) -> None:
        super().__init__(ctx, parent)
        self.calibration = None
        self._model_warning = False  # the notice says the loaded model refuses the calibrated rig
        self.load_button = QPushButton("Load calibration.json…")
        self.load_button.setToolTip("Use an existing calibration for the next captures")
        self.path_label = QLabel("no calibration loaded")
        self.path_label.setWordWrap(True)
        self.rows: dict[str, tuple[QPushButton, QLabel, QLabel]] = {}
        box = QGroupBox("Calibrations")
        grid = QGridLayout(box)
        for r, (kind, name, what) in enumerate(KINDS):
            run = QPushButton(f"Run {name.lower()}")
            run.setToolTip(what)
            result = QLabel("—")
            result.setWordWrap(True)
            age = QLabel("never")
            title = QLabel(f"<b>{name}</b><br><small>{what}</small>")
            title.setWordWrap(True)  # the grid fits a 1024 px window
            grid.addWidget(title, r, 0)
            grid.addWidget(run, r, 1)
            grid.addWidget(result, r, 2)
            grid.addWidget(age, r, 3)
            grid.setColumnStretch(2, 1)
            run.clicked.connect(lambda _c=False, k=kind: self.run_calibration(k))
            self.rows[kind] = (run, result, age)
        grid.setColumnMinimumWidth(0, 220)  # titles in two or three lines, not four
        self.progress = ProgressWithEta()
        self.details = QPlainTextEdit()
        self.details.setReadOnly(True)
        self.details.setPlaceholderText("the loaded calibration's contents")
        # a scroll area asks ~70 px by default; the calibrations above need that room on a laptop
        self.details.setMinimumHeight(28)
        r = QHBoxLayout()
        r.addWidget(self.load_button)
        r.addWidget(self.path_label, 1)
        self.rig_label = QLabel("no rig loaded")
        self.rig_label.setWordWrap(True)
        self.rig_label.setToolTip("Nominal: the rig file as designed. Calibrated: a rig file with each LED's "
                                  "measured values (LED geometry); a model is trained for one of them")
        self.body.addWidget(self.rig_label)
        self.tabs = QTabWidget()
        files = QWidget()
        fl = QVBoxLayout(files)
        fl.setContentsMargins(0, 4, 0, 0)
        fl.addLayout(r)
        fl.addWidget(box)
        fl.addWidget(self.progress)
        fl.addWidget(self.details, 1)
        self.tabs.addTab(files, "Camera, colour, albedo, LED power")
        from app.studio.panels.led_geometry_view import LedGeometryView

        self.led_geometry = LedGeometryView(self)
        self.tabs.addTab(self.led_geometry, "LED geometry")
        self.body.addWidget(self.tabs, 1)
        self.load_button.clicked.connect(self._browse)
        self._stamps: dict[str, dt.datetime | None] = {}  # each result's time, for its age
        self.age_timer = QTimer(self)
        self.age_timer.setInterval(AGE_REFRESH_MS)
        self.age_timer.timeout.connect(self.refresh_ages)
        self.age_timer.start()
        self.state.rig_changed.connect(self._rig_changed)
        self.state.device_changed.connect(lambda _c: self._mark_calibration())
        self._check_available()

    def _rig_changed(self, rig) -> None:
        """Drop a calibration of another rig; reload the one at this rig's default place (work of
        an earlier run of the studio is not forgotten)."""
        self.rig_label.setText(f"rig in use: {rig_kind_html(rig)}")
        if self._model_warning and not is_calibrated(rig):
            self.show_notice("")  # back on the nominal rig: the loaded model's warning is over
            self._model_warning = False
        if self.calibration is not None and not self._fits(self.calibration, rig):
            self._forget()
        if self.calibration is None and has_part("pipeline.calibration.model"):
            default = self.calibration_file()
            if default.exists():
                log.info("reloading the calibration %s", default)
                self.load(default)
        self._mark_calibration()

    @staticmethod
    def _fits(cal, rig) -> bool:
        try:
            cal.check_rig(rig, "calibration")
        except Exception:  # a mismatch is reported when the user loads it, not when the rig changes
            return False
        return True

    def _forget(self) -> None:
        self.calibration = None
        self._stamps = {}
        self.state.set_calibration(None)
        self.path_label.setText("no calibration loaded")
        self.details.clear()
        for _run, result, age in self.rows.values():
            result.setText("—")
            age.setText("never")

    def optional(self) -> bool:
        """Calibration is optional on the virtual rig (the rig file's nominal values are used)."""
        if self.state.client is not None:
            return self.state.virtual is not None
        return self.ctx.settings.get("device_url") == "virtual"

    def _mark_calibration(self, force: bool = False) -> None:
        """Mark the step (see ``calibration_mark``). A running calibration keeps its mark unless
        ``force`` (its result has just been loaded)."""
        if not force and self.state.step_state(Step.CALIBRATE) == StepState.RUNNING:
            return
        self.mark(*self.calibration_mark())

    def calibration_mark(self, extra: str = "") -> tuple[StepState, str]:
        """Done when all four are calibrated, or when any is on the virtual rig; not started when
        none is; otherwise (a real rig, some missing) it needs attention. A calibrated rig in use
        (LED geometry) and ``extra`` are added to the note."""
        cal, optional = self.calibration, self.optional()
        done = [] if cal is None else self._done_parts(cal)
        parts = [f"{', '.join(done)} calibrated" if len(done) < 4 else "all four calibrated"] if done else []
        if is_calibrated(self.state.rig):  # the rig in use is a calibrated rig file
            parts.append("calibrated rig in use")
        if extra:
            parts.append(extra)
        if not parts:
            return StepState.NOT_STARTED, "optional on the virtual rig" if optional else ""
        return StepState.DONE if len(done) == 4 or optional else StepState.ATTENTION, "; ".join(parts)

    @staticmethod
    def _done_parts(cal) -> list[str]:
        parts = {"camera": cal.camera is not None, "colour": bool(cal.color_info),
                 "albedo": bool(cal.albedo_info), "LEDs": cal.led_power is not None}
        return [k for k, v in parts.items() if v]

    def _check_available(self) -> None:
        if not has_part("pipeline.calibration.model"):
            self.show_notice("Calibration is not available in this build: pipeline.calibration is "
                             "missing. Captures use the rig file's nominal camera, colour and LED power.",
                             "missing")
            self.load_button.setEnabled(False)
            for run, _r, _a in self.rows.values():
                run.setEnabled(False)

    def calibration_file(self) -> Path:
        """Where results go: the loaded calibration.json, else one per rig under the sessions folder."""
        if self.state.calibration_path is not None:
            return self.state.calibration_path
        rig = self.state.rig
        name = "rig" if rig is None else rig.name
        if is_calibrated(rig):  # a calibrated rig file has its own hash: its own calibration.json
            name = f"{name}-{rig.hash[:12]}"
        return Path(self.ctx.settings.get("sessions_root")) / "calibration" / name / "calibration.json"

    def _browse(self) -> None:
        path, _ = QFileDialog.getOpenFileName(self, "calibration.json", "", "Calibration (*.json)")
        if path:
            self.load(Path(path))

    def load(self, path: Path) -> None:
        from app.studio.parts import need_attr

        try:
            cal = need_attr("pipeline.calibration.model", "Calibration", "Calibration").load(path)
            if self.state.rig is not None:
                cal.check_rig(self.state.rig, path)
        except Exception as exc:
            self.ctx.sink.report(exc, "Loading the calibration")
            self.mark(StepState.ATTENTION, "the calibration could not be used")
            return
        self.calibration = cal
        self.state.set_calibration(Path(path))
        self.path_label.setText(breakable(path))
        self.show_results(cal)
        self.details.setPlainText(Path(path).read_text(encoding="utf-8")[:20000])
        self._mark_calibration(force=True)

    def show_results(self, cal) -> None:
        """One line per calibration: its result and its age."""
        when = parse_utc(getattr(cal, "updated_utc", ""))

        def row(kind: str, text: str, info: dict, done: bool) -> None:
            _run, result, _age = self.rows[kind]
            result.setText(text if done else "not calibrated (nominal values)")
            stamp = parse_utc(str(info.get("updated_utc", ""))) if info else None
            self._stamps[kind] = (stamp or when) if done else None

        rms = cal.camera_info.get("rms_px")
        row("camera", f"reprojection error {rms:.3f} px over {cal.camera_info.get('views', '?')} views"
            if isinstance(rms, float) else "camera calibrated", cal.camera_info, cal.camera is not None)
        m = cal.color_matrix
        swatch = self._colour_swatches(m, cal.color_info)
        row("color", "matrix " + "; ".join(" ".join(f"{v:.3f}" for v in r) for r in m) + swatch,
            cal.color_info, bool(cal.color_info))
        row("albedo", f"albedo scale {cal.albedo_scale:.4f}", cal.albedo_info, bool(cal.albedo_info))
        if cal.led_power is not None:
            p = cal.led_power
            row("leds", f"relative LED power {p.min():.3f} .. {p.max():.3f} (mean {p.mean():.3f}) over "
                f"{p.size} LEDs", cal.led_info, True)
        else:
            row("leds", "", {}, False)
        self.refresh_ages()

    def refresh_ages(self) -> None:
        """Each result's age from its time (on a timer: "just now" does not stay true)."""
        now = now_utc()
        for kind, (_run, _result, age) in self.rows.items():
            age.setText(age_text(self._stamps.get(kind), now))

    @staticmethod
    def _colour_swatches(matrix, info: dict | None = None) -> str:
        """All 24 ColorChecker patches as small HTML swatches: the reference, what the camera saw
        (at the reference's level) and the corrected values, with the residual of each row."""
        import numpy as np

        patches = (info or {}).get("patch_albedo")
        try:
            if patches:
                ref, before, after = (np.asarray(patches[k], dtype=float).reshape(24, 3)
                                      for k in ("reference", "before", "after"))
            else:  # a calibration from before detection recorded no patches: what M implies
                from pipeline.physics.colorchecker import reference_linear

                ref = after = reference_linear()
                before = ref @ np.linalg.inv(matrix).T
        except (ImportError, ValueError, TypeError, np.linalg.LinAlgError):
            return ""
        from widgets._qimage import linear_to_srgb8

        def cells(rows) -> str:
            return "".join('<span style="background-color: rgb({},{},{})">&nbsp;&nbsp;&nbsp;</span>'.format(
                *(int(x) for x in linear_to_srgb8(np.asarray(rgb)))) for rgb in rows)

        def err(rows) -> str:  # relative RMS against the reference, as fit_color reports it
            rel = np.sqrt(np.mean(np.sum((rows - ref) ** 2, -1)) / np.mean(np.sum(ref ** 2, -1)))
            return f"{100 * rel:.1f} %"

        return (f"<br>reference&nbsp;{cells(ref)}<br>camera&nbsp;&nbsp;&nbsp;&nbsp;{cells(before)} "
                f"{err(before)}<br>corrected {cells(after)} {err(after)}")

    def run_calibration(self, kind: str, session_folder: Path | None = None) -> None:
        """Run one calibration on a worker. On a real rig colour/albedo/LEDs ask for the target's
        session; the virtual rig photographs its own targets."""
        from app.studio import calibration_jobs as jobs
        from app.studio.errors import ErrorReport

        st = self.state
        if st.rig is None:
            self.ctx.sink.report_message(ErrorReport("Calibrate", "load a rig first (step 1)"))
            return
        cal_path = self.calibration_file()
        cal_path.parent.mkdir(parents=True, exist_ok=True)
        if kind == "camera":
            images = plane = None
            if st.virtual is None:
                folder = QFileDialog.getExistingDirectory(self, "Folder of ChArUco photographs")
                plane_file, _ = QFileDialog.getOpenFileName(self, "Photograph of the board on the plane")
                if not folder or not plane_file:
                    return
                images, plane = Path(folder), Path(plane_file)
            args = (jobs.camera_job, st.rig, cal_path, images, plane)
        else:
            if st.virtual is None and session_folder is None:
                folder = QFileDialog.getExistingDirectory(self, f"Session of the {kind} target")
                if not folder:
                    return
                session_folder = Path(folder)
            if st.virtual is not None and st.client is None:
                self.ctx.sink.report_message(ErrorReport("Calibrate", "connect to the virtual rig first"))
                return
            patterns = st.model.patterns_uint8() if st.model is not None else _flat_patterns(st.rig)
            args = (jobs.target_session_job, kind, st.rig, st.client, st.virtual, patterns, cal_path,
                    session_folder)
        # Photographing a colour or albedo target uploads its patterns: the slots change.
        uploads = kind in ("color", "albedo") and session_folder is None
        if uploads:
            st.set_device_patterns(None)
        for run, _r, _a in self.rows.values():
            run.setEnabled(False)
        self.progress.begin(1, kind)
        self.mark(StepState.RUNNING, f"calibrating {kind}")

        def calibrated(_cal) -> None:
            if uploads and st.client is not None and len(patterns) <= st.client.device_info.slots:
                st.set_device_patterns(patterns)
            self._calibrated(kind, cal_path)

        self.ctx.run(f"calibrate {kind}", *args, on_yield=self._progress, on_return=calibrated,
                     on_error=lambda _e: self.mark(StepState.ATTENTION, f"{kind} calibration failed"),
                     on_cancel=lambda: self.mark(StepState.ATTENTION, f"{kind} calibration cancelled"),
                     on_finish=self._finished, context=f"{kind.capitalize()} calibration")

    def led_geometry_done(self, result) -> None:
        """An LED geometry run wrote a calibrated rig file: the step says so, and warns when the
        loaded model would not take it."""
        self.mark(*self.calibration_mark("LED geometry measured"))
        self.warn_about_model(result.rig_path)

    def warn_about_model(self, rig_path: Path) -> None:
        """The loaded model and the calibrated rig: a model of the nominal rig refuses it (rig hash),
        so say now what using that rig needs, not when a capture fails."""
        model = self.state.model
        if model is None or not hasattr(model, "rig_mismatch"):
            return
        from pipeline.physics.rig import load_rig

        try:
            why = model.rig_mismatch(load_rig(rig_path))
        except Exception as exc:  # the file was just written; if it cannot be read, say that instead
            self.ctx.sink.report(exc, "Reading the calibrated rig")
            return
        if why:
            if model.trained_for_nominal_rig():  # the usual case, said short: the log has the whole line
                why = (f"{Path(str(model.path)).name} was trained for the nominal rig {model.rig_name!r}; "
                       "a calibrated rig needs a model trained for it: lumistage train --rig "
                       f"{rig_path} --out RUN")
            log.warning("%s", why)
            self.show_notice(breakable_html(why), "warning")
            self._model_warning = True

    def _progress(self, value) -> None:
        if isinstance(value, tuple) and len(value) >= 2:
            self.progress.report(int(value[0]), int(value[1]), str(value[2]) if len(value) > 2 else "")

    def _calibrated(self, kind: str, path: Path) -> None:
        log.info("%s calibration written to %s", kind, path)
        self.progress.end(f"{kind} calibration written to {path}")
        self.load(path)

    def _finished(self) -> None:
        for run, _r, _a in self.rows.values():
            run.setEnabled(True)


def _flat_patterns(rig):
    """Without a model, the targets are photographed under every LED at once (and half of them)."""
    import numpy as np

    full = np.full(rig.num_leds, 255, np.uint8)
    half = full.copy()
    half[1::2] = 0
    return np.stack([full, half])


def parse_utc(text: str) -> dt.datetime | None:
    if not text:
        return None
    try:
        when = dt.datetime.fromisoformat(text.replace("Z", "+00:00"))
    except ValueError:
        return None
    return when if when.tzinfo else when.replace(tzinfo=dt.UTC)
