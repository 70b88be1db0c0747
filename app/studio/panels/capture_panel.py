"""Step 4, Capture: a session folder, the camera and exposure, then one HDR photograph per pattern.

The capture itself is ``pipeline.acquisition.capture.run_capture`` (a generator) on a worker;
pause and cancel are honoured between images, and a cancelled or crashed session resumes
where it stopped (images already on disk are verified, not retaken).
"""

from __future__ import annotations

import logging
import time
from pathlib import Path

import numpy as np
from PySide6.QtWidgets import (
    QCheckBox,
    QComboBox,
    QDoubleSpinBox,
    QFileDialog,
    QFormLayout,
    QGroupBox,
    QHBoxLayout,
    QLabel,
    QLineEdit,
    QPushButton,
    QSpinBox,
    QSplitter,
    QVBoxLayout,
    QWidget,
)

from app.studio.panels.base import Panel, ProgressWithEta
from app.studio.parts import need_attr
from app.studio.session_state import Step, StepState
from widgets._qimage import linear_to_srgb8, rgb_to_qimage
from widgets.image_canvas import ImageCanvas
from widgets.image_stack_view import ImageStackView

log = logging.getLogger("lumistage.studio.capture")

SAMPLES = ("glossy-checker", "brushed-metal", "leather", "woven-fabric")


def make_camera(_token, spec: str, rig, virtual, binning: int, seed: int = 0):
    """Worker job: a camera from 'virtual:SAMPLE' (needs the virtual rig) or 'opencv:INDEX'."""
    from pipeline.errors import LumistageError

    kind, _, arg = spec.partition(":")
    if kind == "virtual":
        if virtual is None:
            raise LumistageError("the virtual camera only sees the virtual rig's LEDs; connect to "
                                 "'virtual' in step 1, or pick an OpenCV camera")
        load_sample = need_attr("pipeline.acquisition.samples", "load_sample", "The virtual camera")
        camera_cls = need_attr("pipeline.acquisition.virtual_camera", "VirtualCamera", "The virtual camera")
        # Texels no finer than the binned camera pixels (about 1.25 mm x binning on the
        # sample), so every texel of the reconstruction holds a pixel and the maps are dense.
        sample = load_sample(arg or "glossy-checker", max(8, 96 // max(1, binning)))
        return camera_cls(rig, sample, virtual.controller.led_state, seed=seed, binning=binning)
    if kind == "opencv":
        camera_cls = need_attr("pipeline.acquisition.camera", "OpenCvCamera", "OpenCV cameras")
        return camera_cls(int(arg or 0))
    raise LumistageError(f"unknown camera {spec!r}: use virtual:SAMPLE or opencv:INDEX")


def preview_job(_token, camera, client, pattern: np.ndarray | None, exposure_s: float):
    """Worker job: light a pattern (or every LED at a quarter) and take one frame."""
    c = client.info().num_leds
    if pattern is not None:
        client.upload_pattern(0, pattern)
        client.show(0)
    else:
        client.set_leds(list(range(c)), [64] * c)
    frame = camera.capture(exposure_s)
    client.all_off()
    return frame


class _TokenBridge:
    """run_capture's token protocol on top of the worker's CancelToken."""

    def __init__(self, token) -> None:
        self.token = token

    def checkpoint(self) -> None:
        self.token.checkpoint()

    @property
    def cancelled(self) -> bool:
        return self.token.cancelled()


class SessionReady:
    """The first report of a capture job: the session it writes (created on the worker)."""

    def __init__(self, session) -> None:
        self.session = session


def create_session(folder: Path, rig, model, camera, calibration):
    """``Session.create`` for a patterns capture with the model's 8-bit patterns; the virtual
    camera's sample becomes the session's ground truth."""
    session_cls = need_attr("pipeline.acquisition.session", "Session", "Capture sessions")
    return session_cls.create(
        folder, rig=rig, kind="patterns", camera=camera.describe(), camera_model=camera.model,
        patterns=model.patterns_uint8(),
        model={"name": Path(str(model.path)).name, "path": str(model.path), "sha256": model.sha256,
               "num_patterns": int(model.num_patterns)},
        ground_truth=getattr(camera, "sample", None), calibration=calibration)


def capture_job(token, session, camera, client, bracket, create: tuple | None = None):
    """Worker job: create the session when ``create`` gives (folder, rig, model, calibration),
    then ``run_capture``; each photograph is a progress report and a pause/cancel point."""
    run_capture = need_attr("pipeline.acquisition.capture", "run_capture", "Capturing")
    if session is None:
        folder, rig, model, calibration = create
        session = create_session(folder, rig, model, camera, calibration)
        log.info("session %s created (%d patterns)", folder, model.num_patterns)
    yield SessionReady(session)
    yield from run_capture(session, camera, client, bracket=bracket, token=_TokenBridge(token))
    return session.folder


class CapturePanel(Panel):
    step = Step.CAPTURE
    title = "4. Capture"
    help_text = ("Name the session, check the picture with <b>Preview</b>, then <b>Start capture</b>: "
                 "each pattern is shown and photographed (HDR). <b>Pause</b> and <b>Cancel</b> act between "
                 "photographs; <b>Resume</b> finishes an interrupted session without retaking what is done.")

    def __init__(self, ctx, parent=None) -> None:
        super().__init__(ctx, parent)
        s = ctx.settings
        self.camera = None
        self.camera_key = None
        self.worker = None
        self.session = None
        self._stacked: set[int] = set()  # pattern indices listed in the photograph stack
        self.root_edit = QLineEdit(s.get("sessions_root"))
        self.root_edit.setToolTip("Folder that holds your sessions")
        self.root_button = QPushButton("…")
        self.name_edit = QLineEdit(self._default_name())
        self.name_edit.setToolTip("The session's folder name")
        self.open_button = QPushButton("Open session…")
        self.open_button.setToolTip("Open an existing session to look at it or resume it")
        self.camera_combo = QComboBox()
        for name in SAMPLES:
            self.camera_combo.addItem(f"virtual camera, sample {name}", f"virtual:{name}")
        self.camera_combo.addItem("OpenCV camera 0", "opencv:0")
        index = self.camera_combo.findData(s.get("camera"))
        self.camera_combo.setCurrentIndex(max(0, index))
        self.camera_combo.setToolTip("The virtual camera renders a synthetic sample with known ground truth")
        self.binning = QSpinBox()
        self.binning.setRange(1, 16)
        self.binning.setValue(2)
        self.binning.setToolTip("Virtual camera pixel binning: 2 gives 128 x 102 on mini (faster)")
        self.auto_exposure = QCheckBox("meter automatically")
        self.auto_exposure.setChecked(True)
        self.auto_exposure.setToolTip("Meter the base exposure on the first pattern (recommended)")
        self.exposure_ms = QDoubleSpinBox()
        self.exposure_ms.setRange(0.001, 30000)
        self.exposure_ms.setDecimals(3)
        self.exposure_ms.setValue(s.get("exposure_ms"))
        self.exposure_ms.setSuffix(" ms")
        self.exposure_ms.setToolTip("Longest exposure of each bracket (also used by Preview)")
        self.brackets = QSpinBox()
        self.brackets.setRange(1, 5)
        self.brackets.setValue(s.get("brackets"))
        self.brackets.setToolTip("At least this many exposures per photograph, each 8x shorter")
        self.preview_button = QPushButton("Preview")
        self.preview_button.setToolTip("Light the first pattern and take one photograph")
        self.start_button = QPushButton("Start capture")
        self.start_button.setToolTip("Create the session and photograph every pattern")
        self.pause_button = QPushButton("Pause")
        self.resume_button = QPushButton("Resume")
        self.resume_button.setToolTip("Continue a paused capture, or finish an interrupted session")
        self.cancel_button = QPushButton("Cancel")
        self.cancel_button.setToolTip("Stop after the photograph in progress; finished ones are kept")
        self.progress = ProgressWithEta()
        self.preview = ImageCanvas(placeholder="Preview shows one photograph here")
        self.stack = ImageStackView(placeholder="the captured photographs appear here")

        session_box = QGroupBox("Session")
        sf = QFormLayout(session_box)
        r = QHBoxLayout()
        r.addWidget(self.root_edit, 1)
        r.addWidget(self.root_button)
        sf.addRow("folder", r)
        r = QHBoxLayout()
        r.addWidget(self.name_edit, 1)
        r.addWidget(self.open_button)
        sf.addRow("name", r)
        cam_box = QGroupBox("Camera and exposure")
        cf = QFormLayout(cam_box)
        cf.addRow("camera", self.camera_combo)
        cf.addRow("binning", self.binning)
        r = QHBoxLayout()
        r.addWidget(self.exposure_ms)
        r.addWidget(self.auto_exposure)
        cf.addRow("exposure", r)
        cf.addRow("exposures per photo", self.brackets)
        buttons = QHBoxLayout()
        for b in (self.preview_button, self.start_button, self.pause_button, self.resume_button,
                  self.cancel_button):
            buttons.addWidget(b)
        left = QWidget()
        ll = QVBoxLayout(left)
        ll.setContentsMargins(0, 0, 0, 0)
        ll.addWidget(session_box)
        ll.addWidget(cam_box)
        ll.addLayout(buttons)
        ll.addWidget(self.progress)
        ll.addWidget(QLabel("preview (raw sensor counts, sRGB display)"))
        ll.addWidget(self.preview, 1)
        split = QSplitter()
        split.addWidget(left)
        split.addWidget(self.stack)
        split.setStretchFactor(1, 1)
        self.body.addWidget(split, 1)

        self.root_button.clicked.connect(self._browse_root)
        self.open_button.clicked.connect(self._browse_session)
        self.preview_button.clicked.connect(self.take_preview)
        self.start_button.clicked.connect(self.start)
        self.pause_button.clicked.connect(self.pause)
        self.resume_button.clicked.connect(self.resume)
        self.cancel_button.clicked.connect(self.cancel)
        self.state.device_changed.connect(lambda _c: self._drop_camera_if_stale())
        self.state.rig_changed.connect(lambda _r: self._drop_camera())
        self.state.model_changed.connect(lambda _m: self._buttons())
        self._buttons()

    @staticmethod
    def _default_name() -> str:
        return time.strftime("session-%Y%m%d-%H%M%S")

    def _browse_root(self) -> None:
        folder = QFileDialog.getExistingDirectory(self, "Sessions folder", self.root_edit.text())
        if folder:
            self.root_edit.setText(folder)

    def _browse_session(self) -> None:
        folder = QFileDialog.getExistingDirectory(self, "Open a session", self.root_edit.text())
        if folder:
            self.open_session(Path(folder))

    def session_folder(self) -> Path:
        return Path(self.root_edit.text()).expanduser() / self.name_edit.text().strip()

    def set_session_folder(self, folder: Path) -> None:
        self.root_edit.setText(str(folder.parent))
        self.name_edit.setText(folder.name)

    def _buttons(self) -> None:
        running = self.worker is not None
        paused = running and self.worker.token.paused
        ready = self.state.client is not None and self.state.rig is not None
        self.preview_button.setEnabled(ready and not running)
        self.start_button.setEnabled(ready and self.state.model is not None and not running)
        self.pause_button.setEnabled(running and not paused)
        resumable = self.session is not None and not self.session.complete
        self.resume_button.setEnabled(paused or (ready and not running and resumable))
        self.cancel_button.setEnabled(running)
        if not running:
            checks = ((self.state.client is not None, "connect the LED controller (step 1)"),
                      (self.state.model is not None, "load a model (step 3)"))
            needs = [what for ok, what in checks if not ok]
            self.progress.end("before capturing: " + " and ".join(needs) if needs else
                              ("ready: Preview, then Start capture" if self.session is None
                               else self.progress.format()))

    # -- camera ------------------------------------------------------------------------
    def _drop_camera(self) -> None:
        if self.camera is not None and self.worker is None:
            self.camera.close()
        self.camera = self.camera_key = None

    def _drop_camera_if_stale(self) -> None:
        if self.camera_key is not None and self.camera_key[2] is not self.state.virtual:
            self._drop_camera()
        self._buttons()

    def with_camera(self, then) -> None:
        """Run ``then(camera)`` once the chosen camera exists (made on a worker: it can be slow)."""
        spec = self.camera_combo.currentData()
        key = (spec, self.binning.value(), self.state.virtual, id(self.state.rig))
        if self.camera is not None and self.camera_key == key:
            then(self.camera)
            return
        self._drop_camera()
        self.ctx.settings.set("camera", spec)
        self.progress.end(f"opening {spec}…")

        def made(camera) -> None:
            self.camera, self.camera_key = camera, key
            log.info("camera %s: %d x %d", spec, camera.width, camera.height)
            then(camera)

        self.ctx.run("open camera", make_camera, spec, self.state.rig, self.state.virtual,
                     self.binning.value(), on_return=made, context=f"Opening camera {spec}")

    # -- preview -----------------------------------------------------------------------
    def take_preview(self) -> None:
        client = self.state.client
        model = self.state.model
        pattern = None if model is None else model.patterns_uint8()[0]
        exposure = self.exposure_ms.value() / 1000

        def go(camera) -> None:
            self.ctx.run("preview", preview_job, camera, client, pattern, exposure,
                         on_return=self._show_preview, context="Preview")

        self.with_camera(go)

    def _show_preview(self, frame: np.ndarray) -> None:
        full = 4095.0
        sat = float(np.mean(frame >= full * 0.97)) * 100
        self.preview.set_image(rgb_to_qimage(linear_to_srgb8(frame / full)))
        advice = (" — shorten the exposure" if sat > 5
                  else " — lengthen the exposure" if frame.max() < 400 else "")
        self.progress.end(f"preview at {self.exposure_ms.value():g} ms: max {float(frame.max()):.0f} of 4095 "
                          f"counts, {sat:.1f} % saturated{advice} (capture meters its own exposure)")
        if self.state.step_state(Step.CAPTURE) == StepState.NOT_STARTED:
            self.mark(StepState.NOT_STARTED, "preview taken — Start capture")

    # -- capture -----------------------------------------------------------------------
    def _bracket(self):
        if self.auto_exposure.isChecked():
            return None
        settings_cls = need_attr("pipeline.acquisition.hdr", "BracketSettings", "Capturing")
        return settings_cls(base_exposure_s=self.exposure_ms.value() / 1000,
                            min_frames=self.brackets.value(),
                            max_frames=max(self.brackets.value(), 5))

    def start(self) -> None:
        folder = self.session_folder()
        if (folder / "manifest.json").exists():
            self.open_session(folder)
            self.resume()
            return
        self.ctx.settings.set("exposure_ms", self.exposure_ms.value())
        self.ctx.settings.set("brackets", self.brackets.value())
        self.with_camera(lambda camera: self._create_and_run(folder, camera))

    def _create_and_run(self, folder: Path, camera) -> None:
        self._run(None, camera, (folder, self.state.rig, self.state.model, self.state.calibration_path))

    def open_session(self, folder: Path) -> None:
        try:
            session_cls = need_attr("pipeline.acquisition.session", "Session", "Capture sessions")
            session = session_cls.open(folder)
        except Exception as exc:
            self.ctx.sink.report(exc, "Opening the session")
            return
        self.session = session
        self.set_session_folder(Path(folder))
        self.state.set_session(Path(folder))
        self._fill_stack(session)
        done, total = len(session.completed()), session.num_images
        if session.complete:
            self.mark(StepState.DONE, f"{total} photographs")
        else:
            self.mark(StepState.ATTENTION, f"{done} of {total} photographs — Resume to finish")
        self.progress.report(done, total, "complete" if session.complete else "incomplete")
        self._buttons()

    def _fill_stack(self, session) -> None:
        # One entry per pattern: a resumed or re-verified capture can report an image that
        # is already listed (the entries load from disk, so the newest file is shown).
        self._stacked = set(session.completed())
        items = [(f"pattern {i + 1}", (lambda i=i: session.image(i))) for i in sorted(self._stacked)]
        self.stack.set_items(items)

    def resume(self) -> None:
        if self.worker is not None:
            self.worker.resume()
            self.mark(StepState.RUNNING, "capturing")
            self._buttons()
            return
        if self.session is None:
            return
        self.with_camera(lambda camera: self._run(self.session, camera))

    def _run(self, session, camera, create: tuple | None = None) -> None:
        """Capture into ``session``, or into a new one made on the worker from ``create``."""
        if session is not None:
            self._session_ready(session)
        else:
            self.stack.clear()
            self._stacked = set()
        self.progress.begin(session.num_images if session is not None else 1, "capture")
        self.mark(StepState.RUNNING, "capturing")
        self.worker = self.ctx.run("capture", capture_job, session, camera, self.state.client,
                                   self._bracket(), create, on_yield=self._event, on_return=self._done,
                                   on_cancel=self._cancelled,
                                   on_error=lambda _e: self.mark(StepState.ATTENTION,
                                                                 "capture stopped — Resume to finish"),
                                   on_finish=self._finished, context="Capture")
        self._buttons()

    def _session_ready(self, session) -> None:
        self.session = session
        self.state.set_session(session.folder)
        self._fill_stack(session)

    def _event(self, event) -> None:
        if isinstance(event, SessionReady):
            self._session_ready(event.session)
            return
        self.progress.report(event.done, event.total, event.message)
        if event.stage == "image" and event.index is not None and event.index not in self._stacked:
            session = self.session
            self._stacked.add(event.index)
            self.stack.append(f"pattern {event.index + 1}", lambda i=event.index: session.image(i))

    def _done(self, folder) -> None:
        log.info("capture complete: %s", folder)
        self.mark(StepState.DONE, f"{self.session.num_images} photographs")

    def _cancelled(self) -> None:
        done = len(self.session.completed()) if self.session else 0
        total = self.session.num_images if self.session else 0
        self.progress.end(f"cancelled: {done} of {total} photographs kept — Resume to finish")
        self.mark(StepState.ATTENTION, f"cancelled at {done} of {total} — Resume to finish")

    def _finished(self) -> None:
        self.worker = None
        self._buttons()

    def pause(self) -> None:
        if self.worker is not None:
            self.worker.pause()
            self.progress.end("paused after the photograph in progress — Resume continues")
            self.mark(StepState.ATTENTION, "paused")
            self._buttons()

    def cancel(self) -> None:
        if self.worker is not None:
            self.worker.cancel()

    def shutdown(self) -> None:
        if self.worker is not None:
            self.worker.cancel()
