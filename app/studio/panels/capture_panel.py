"""Step 4, Capture: a session folder, the camera and exposure, then one HDR photograph per pattern.

The capture itself is ``pipeline.acquisition.capture.run_capture`` (a generator) on a worker;
pause and cancel are honoured between images, and a cancelled or crashed session resumes
where it stopped (images already on disk are verified, not retaken).
"""

from __future__ import annotations

import logging
import re
import time
from pathlib import Path

import numpy as np
from PySide6.QtWidgets import (
    QCheckBox,
    QDoubleSpinBox,
    QFileDialog,
    QFormLayout,
    QFrame,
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
from app.studio.panels.device_picker import DevicePicker, camera_entries
from app.studio.parts import need_attr
from app.studio.session_state import Step, StepState
from widgets._qimage import linear_to_srgb8, rgb_to_qimage
from widgets.histogram_view import HistogramView
from widgets.image_canvas import ImageCanvas
from widgets.image_stack_view import ImageStackView

log = logging.getLogger("lumistage.studio.capture")

SAMPLES = ("glossy-checker", "brushed-metal", "leather", "woven-fabric")
NUMBERED = re.compile(r"^(.*)-(\d{3,})$")  # session-001, self-test-002


FULL_COUNTS = 4095.0  # the cameras' 12-bit full scale (pipeline.acquisition.camera.FULL_SCALE)
CLIP_FRACTION = 0.97  # at or above this fraction of full scale a pixel counts as saturated


def noise_floor_counts(camera) -> float:
    """The camera's read noise in counts when it states it (the virtual camera), else one count."""
    noise = getattr(camera, "noise", None)
    if noise is not None and hasattr(noise, "read_noise_e") and getattr(noise, "full_well_e", 0) > 0:
        return float(noise.read_noise_e * FULL_COUNTS / noise.full_well_e * getattr(camera, "gain", 1.0))
    return 1.0


def holds_session(folder: Path) -> bool:
    return (folder / "manifest.json").exists()


def next_free_name(root: Path, name: str) -> str:
    """The first name after ``name`` (``session-001`` → ``session-002``, ``take`` → ``take-002``)
    whose folder under ``root`` holds no session."""
    m = NUMBERED.match(name)
    base, k, width = (m.group(1), int(m.group(2)), len(m.group(2))) if m else (name, 1, 3)
    while True:
        k += 1
        candidate = f"{base}-{k:0{width}d}"
        if not holds_session(root / candidate):
            return candidate


def first_free_name(root: Path, base: str = "session") -> str:
    """``session-001``, or the first number after it that is free under ``root``."""
    first = f"{base}-001"
    return first if not holds_session(root / first) else next_free_name(root, first)


def session_sample(session) -> str:
    """What a session photographed, for people: the virtual camera's sample, else the camera."""
    camera = session.manifest.get("camera") or {}
    if camera.get("kind") == "virtual":
        return f"sample {camera.get('sample') or '?'}"
    return f"camera {camera.get('kind', '?')}"


def pattern_name(session, index: int) -> str:
    """What photograph ``index`` of a session shows: "pattern 3 of 16 (mini-16)"."""
    model = (session.manifest.get("model") or {}).get("name")
    return f"pattern {index + 1} of {session.num_images}" + (f" ({model})" if model else "")


def session_camera_spec(session) -> str | None:
    """The camera picker's value that photographed ``session`` (None: not one we can tell)."""
    camera = session.manifest.get("camera") or {}
    if camera.get("kind") == "virtual" and camera.get("sample") in SAMPLES:
        return f"virtual:{camera['sample']}"
    if camera.get("kind") == "genicam" and camera.get("serial"):
        return f"genicam:{camera['serial']}"
    if camera.get("kind") == "opencv" and camera.get("index") is not None:
        return f"opencv:{camera['index']}"
    return None


def make_camera(_token, spec: str, rig, virtual, binning: int, seed: int = 0):
    """Worker job: a camera from 'virtual:SAMPLE' (needs the virtual rig), 'opencv:INDEX' or
    'genicam[:SERIAL]' (its producers from GENICAM_GENTL64_PATH). A real camera's pixel-to-plane
    model is the rig file's camera at the camera's size, as for ``lumistage capture``."""
    from pipeline.errors import LumistageError

    kind, _, arg = spec.partition(":")
    if kind == "virtual":
        if virtual is None:
            raise LumistageError("the virtual camera only sees the virtual rig's LEDs; connect to "
                                 "'virtual' in step 1, or pick an OpenCV camera")
        load_sample = need_attr("pipeline.acquisition.samples", "load_sample", "The virtual camera")
        texels_seen_by = need_attr("pipeline.acquisition.samples", "texels_seen_by", "The virtual camera")
        camera_cls = need_attr("pipeline.acquisition.virtual_camera", "VirtualCamera", "The virtual camera")
        # texels no finer than the binned camera pixels, so every texel of the reconstruction
        # holds a pixel and the maps are dense (mini at binning 4: 24 across; kang2018 at 16: 64)
        sample = load_sample(arg or "glossy-checker", texels_seen_by(rig.camera, binning))
        return camera_cls(rig, sample, virtual.controller.led_state, seed=seed, binning=binning)
    if kind == "opencv":
        camera_cls = need_attr("pipeline.acquisition.opencv_camera", "OpenCvCamera", "OpenCV cameras")
        camera = camera_cls(int(arg) if arg.isdigit() else (arg or 0))
    elif kind == "genicam":
        camera_cls = need_attr("pipeline.acquisition.genicam_camera", "GenICamCamera", "GenICam cameras")
        camera = camera_cls(arg or None)
    else:
        raise LumistageError(f"unknown camera {spec!r}: use virtual:SAMPLE, opencv:INDEX or genicam:SERIAL")
    pinhole = need_attr("pipeline.acquisition.geometry", "PinholeCamera", "Camera models")
    camera.model = pinhole.from_rig(rig.camera).resized(camera.width, camera.height)
    return camera


def preview_job(_token, camera, client, pattern: np.ndarray | None, exposure_s: float, meter: bool = False,
                region=None):
    """Worker job: light a pattern (or every LED at a quarter) and take one frame after the LEDs'
    settle time; with ``meter``, at the exposure the capture's metering would choose (whole PWM
    periods) instead of ``exposure_s``, and for a lens the program sets at the stop the capture
    would choose for this pattern (no sample pixel of ``region``, the rig's sample region,
    saturated at the shortest exposure). Returns (frame, exposure in seconds, the stop's
    ApertureChoice or None)."""
    info = client.info()
    c = info.num_leds
    if pattern is not None:
        client.upload_pattern(0, pattern)
        client.show(0)
    else:
        client.set_leds(list(range(c)), [64] * c)
    try:
        time.sleep(info.settle_s)  # until then the LEDs may still show what was lit before
        choice = None
        if meter:
            period = 1.0 / info.pwm_hz if info.pwm_hz else None
            choose = need_attr("pipeline.acquisition.aperture", "choose_aperture_for_lit", "Preview")
            choice = choose(camera, region, period)
            meter_exposure = need_attr("pipeline.acquisition.hdr", "meter_exposure", "Preview")
            exposure_s = meter_exposure(camera, None, period_s=period)
        frame = camera.capture(exposure_s)
    finally:
        client.all_off()
    return frame, exposure_s, choice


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


class Photograph:
    """A report of a capture job: photograph ``index`` as written, read back on the worker, so the
    GUI thread shows it without reading and checking the EXR itself (~100 ms a photograph of the
    GUI thread's time under load, the self-test's profile showed)."""

    def __init__(self, index: int, image: np.ndarray) -> None:
        self.index, self.image = index, image


class PatternsOnDevice:
    """A report of a capture job: ``run_capture`` has uploaded and verified these patterns."""

    def __init__(self, patterns: np.ndarray) -> None:
        self.patterns = patterns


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


def capture_job(token, session, camera, client, bracket, create: tuple | None = None,
                validation_photos: int = 0):
    """Worker job: create the session when ``create`` gives (folder, rig, model, calibration),
    then ``run_capture``; each photograph is a progress report and a pause/cancel point.
    ``validation_photos``: held-out photographs to add to a session that has none yet."""
    run_capture = need_attr("pipeline.acquisition.capture", "run_capture", "Capturing")
    if session is None:
        folder, rig, model, calibration = create
        session = create_session(folder, rig, model, camera, calibration)
        log.info("session %s created (%d patterns)", folder, model.num_patterns)
    yield SessionReady(session)
    lights = None
    if validation_photos and not getattr(session, "validation_count", 0):
        choose = need_attr("pipeline.acquisition.validation_lights", "choose_validation_lights",
                           "Validation photographs")
        lights = choose(session.rig(), validation_photos, 0)
    events = run_capture(session, camera, client, bracket=bracket, token=_TokenBridge(token),
                         **({"validation": lights} if lights is not None else {}))
    try:
        uploading = False
        for event in events:
            if uploading and event.stage != "upload":  # the upload before this report worked
                yield PatternsOnDevice(session.patterns())  # read here: a large rig's JSON is slow
            uploading = event.stage == "upload"
            yield event
            if event.stage == "image" and event.index is not None:
                yield Photograph(event.index, session.image(event.index))
    finally:
        events.close()  # a cancel closes this job at its yield: run_capture's cleanup runs too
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
        self._asked: tuple | None = None  # (folder, session, new name) while the ask box is shown
        self._stacked: set[int] = set()  # pattern indices listed in the photograph stack
        self.root_edit = QLineEdit(s.get("sessions_root"))
        self.root_edit.setToolTip("Folder that holds your sessions")
        self.root_button = QPushButton("…")
        self.name_edit = QLineEdit(first_free_name(Path(s.get("sessions_root")).expanduser()))
        self.name_edit.setToolTip("The folder name of the next capture's session; it moves on by itself "
                                  "(session-002, …) once a session is complete")
        self.open_button = QPushButton("Open session…")
        self.open_button.setToolTip("Open an existing session to look at it or resume it")
        # the virtual camera's samples first, then the GenICam and OpenCV cameras found
        self.camera_picker = DevicePicker(
            ctx, "list cameras", [(f"virtual camera, sample {name}", f"virtual:{name}") for name in SAMPLES],
            camera_entries, "The virtual camera renders a synthetic sample with known ground truth; "
            "GenICam cameras come from the GenTL producers in GENICAM_GENTL64_PATH (or type "
            "genicam:SERIAL, opencv:INDEX)")
        self.camera_combo = self.camera_picker.combo
        self.camera_picker.select(s.get("camera"))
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
        self.validation_photos = QSpinBox()
        self.validation_photos.setRange(0, 256)
        self.validation_photos.setValue(s.get("validation_photos"))
        self.validation_photos.setToolTip("Held-out photographs under single LEDs and random patterns, "
                                          "taken after the patterns: the Reconstruct step scores the "
                                          "maps against them (no ground truth needed). 0: none")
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
        self._status = ""  # the capture's last word, shown again once nothing is missing
        self.preview = ImageCanvas(placeholder="Preview shows one photograph here")
        self.preview.setMinimumHeight(80)  # the panel fits a 700 px high window
        self._preview_frame: np.ndarray | None = None
        self.histogram = HistogramView()
        self.histogram_label = QLabel("no preview yet")
        self.histogram_label.setWordWrap(True)
        self.show_clipping = QCheckBox("show clipping")
        self.show_clipping.setChecked(True)
        self.show_clipping.setToolTip("Paint saturated pixels magenta in the preview")
        self.show_clipping.toggled.connect(lambda _on: self._paint_preview())
        # Asked before a capture would reuse a folder that already holds a session.
        self.ask_label = QLabel("")
        self.ask_label.setWordWrap(True)
        self.ask_new = QPushButton("")
        self.ask_new.setToolTip("Capture into a new session under the next free name")
        self.ask_resume = QPushButton("")
        self.ask_resume.setToolTip("Finish the unfinished session with its own camera and sample")
        self.ask_cancel = QPushButton("Cancel")
        self.ask_box = QFrame()
        self.ask_box.setObjectName("ask")
        self.ask_box.setStyleSheet("QFrame#ask { background: #7a4b00; border-radius: 4px; } "
                                   "QLabel { color: white; }")
        ab = QVBoxLayout(self.ask_box)
        ab.setContentsMargins(8, 6, 8, 6)
        ab.addWidget(self.ask_label)
        ar = QHBoxLayout()
        for b in (self.ask_new, self.ask_resume, self.ask_cancel):
            ar.addWidget(b)
        ar.addStretch(1)
        ab.addLayout(ar)
        self.ask_box.setVisible(False)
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
        r = QHBoxLayout()
        r.addWidget(self.camera_combo, 1)
        r.addWidget(self.camera_picker.refresh_button)
        cf.addRow("camera", r)
        cf.addRow("binning", self.binning)
        r = QHBoxLayout()
        r.addWidget(self.exposure_ms)
        r.addWidget(self.auto_exposure)
        cf.addRow("exposure", r)
        r = QHBoxLayout()  # one row: the panel must fit a 1024 x 700 window (docs/studio.md)
        r.addWidget(self.brackets)
        r.addWidget(QLabel("validation photos"))
        r.addWidget(self.validation_photos)
        cf.addRow("exposures per photo", r)
        buttons = QHBoxLayout()
        for b in (self.preview_button, self.start_button, self.pause_button, self.resume_button,
                  self.cancel_button):
            buttons.addWidget(b)
        left = QWidget()
        ll = QVBoxLayout(left)
        ll.setContentsMargins(0, 0, 0, 0)
        ll.addWidget(session_box)
        ll.addWidget(self.ask_box)
        ll.addWidget(cam_box)
        ll.addLayout(buttons)
        ll.addWidget(self.progress)
        pr = QHBoxLayout()
        pr.addWidget(QLabel("preview (raw sensor counts, sRGB display)"), 1)
        pr.addWidget(self.show_clipping)
        ll.addLayout(pr)
        ll.addWidget(self.preview, 1)
        split = QSplitter()
        split.addWidget(left)
        right = QWidget()  # the preview's histogram above the photographs: the panel fits 700 px
        rl = QVBoxLayout(right)
        rl.setContentsMargins(0, 0, 0, 0)
        rl.addWidget(QLabel("preview histogram"))
        rl.addWidget(self.histogram)
        rl.addWidget(self.histogram_label)
        rl.addWidget(self.stack, 1)
        split.addWidget(right)
        split.setStretchFactor(1, 1)
        self.body.addWidget(split, 1)

        self.root_button.clicked.connect(self._browse_root)
        self.open_button.clicked.connect(self._browse_session)
        self.preview_button.clicked.connect(self.take_preview)
        self.start_button.clicked.connect(self.start)
        self.pause_button.clicked.connect(self.pause)
        self.resume_button.clicked.connect(self.resume)
        self.cancel_button.clicked.connect(self.cancel)
        self.ask_new.clicked.connect(self._start_under_next_name)
        self.ask_resume.clicked.connect(self._resume_asked)
        self.ask_cancel.clicked.connect(self._stop_asking)
        for edit in (self.root_edit, self.name_edit):
            edit.textEdited.connect(lambda _t: self._stop_asking())
        self.camera_combo.currentIndexChanged.connect(lambda _i: self._camera_changed())
        self.binning.valueChanged.connect(lambda _v: self._camera_changed())
        self.state.device_changed.connect(lambda _c: self._drop_camera_if_stale())
        self.state.rig_changed.connect(lambda _r: self._drop_camera())
        self.state.model_changed.connect(lambda _m: self._buttons())
        self._buttons()

    def showEvent(self, event) -> None:
        super().showEvent(event)
        self.camera_picker.refresh_once()  # the cameras plugged in, listed in the background

    def _browse_root(self) -> None:
        folder = QFileDialog.getExistingDirectory(self, "Sessions folder", self.root_edit.text())
        if folder:
            self.root_edit.setText(folder)

    def _browse_session(self) -> None:
        folder = QFileDialog.getExistingDirectory(self, "Open a session", self.root_edit.text())
        if folder:
            self.open_session(Path(folder))

    def root(self) -> Path:
        return Path(self.root_edit.text()).expanduser()

    def session_folder(self) -> Path:
        return self.root() / self.name_edit.text().strip()

    def _move_name_on(self, complete: Path) -> None:
        """A complete session takes no more photographs: while the name field still names it, it
        moves on to the next free name (a name the user typed meanwhile is left alone)."""
        if self.session_folder().resolve() == Path(complete).resolve():
            self.name_edit.setText(next_free_name(Path(complete).parent, Path(complete).name))

    def set_session_folder(self, folder: Path) -> None:
        self._stop_asking()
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
                              self._status or "ready: Preview, then Start capture")

    def _say(self, text: str) -> None:
        """The capture's own progress line (not a "before capturing" one): remembered, so it comes
        back once the device or model it waited for is there again."""
        self._status = text
        self.progress.end(text)

    def _report(self, done: int, total: int, message: str = "") -> None:
        self._status = self.progress.report(done, total, message)

    # -- camera ------------------------------------------------------------------------
    def _drop_camera(self) -> None:
        if self.camera is not None and self.worker is None:
            self.camera.close()
        self.camera = self.camera_key = None

    def _camera_changed(self) -> None:
        self._stop_asking()
        self._preview_frame = None  # the last preview shows another camera or sample
        self._paint_preview()
        self.histogram.set_frame(None)
        self.histogram_label.setText(self.histogram.summary())

    def _drop_camera_if_stale(self) -> None:
        if self.camera_key is not None and self.camera_key[2] is not self.state.virtual:
            self._drop_camera()
        self._buttons()

    def with_camera(self, then) -> None:
        """Run ``then(camera)`` once the chosen camera exists (made on a worker: it can be slow)."""
        spec = self.camera_picker.value()
        key = (spec, self.binning.value(), self.state.virtual, id(self.state.rig))
        if self.camera is not None and self.camera_key == key:
            then(self.camera)
            return
        self._drop_camera()
        self.ctx.settings.set("camera", spec)
        self._say(f"opening {spec}…")

        def made(camera) -> None:
            self.camera, self.camera_key = camera, key
            log.info("camera %s: %d x %d", spec, camera.width, camera.height)
            then(camera)

        self.ctx.run("open camera", make_camera, spec, self.state.rig, self.state.virtual,
                     self.binning.value(), on_return=made,
                     on_error=lambda _e: self._say(f"{spec} could not be opened — see the message above"),
                     context=f"Opening camera {spec}")

    # -- preview -----------------------------------------------------------------------
    def take_preview(self) -> None:
        client = self.state.client
        model = self.state.model
        pattern = None if model is None else model.patterns_uint8()[0]
        exposure = self.exposure_ms.value() / 1000

        def go(camera) -> None:
            if pattern is not None:
                self.state.note_slot_written(0, pattern)
            metered = self.auto_exposure.isChecked()
            self.ctx.run("preview", preview_job, camera, client, pattern, exposure, metered,
                         self.state.rig.sample_region,
                         on_return=lambda result: self._show_preview(*result, metered=metered),
                         context="Preview")

        self.with_camera(go)

    def _paint_preview(self) -> None:
        """The preview frame, saturated pixels in magenta when asked (the histogram's red mark)."""
        frame = self._preview_frame
        if frame is None:
            self.preview.set_image(None)
            return
        rgb = linear_to_srgb8(frame / FULL_COUNTS)
        if self.show_clipping.isChecked():
            clipped = (frame >= FULL_COUNTS * CLIP_FRACTION).any(axis=-1)
            rgb[clipped] = (255, 0, 255)
        self.preview.set_image(rgb_to_qimage(rgb))

    def _show_preview(self, frame: np.ndarray, exposure_s: float | None = None, stop=None,
                      metered: bool = False) -> None:
        """``stop``: the ApertureChoice the preview job made (metered, a lens the program sets)."""
        full = FULL_COUNTS
        sat = float(np.mean(frame >= full * CLIP_FRACTION)) * 100
        self._preview_frame = frame
        self._paint_preview()
        self.histogram.set_frame(frame, full, full * CLIP_FRACTION, noise_floor_counts(self.camera))
        self.histogram_label.setText(self.histogram.summary())
        # a metered frame needs no advice: the capture brackets around its own metering
        advice = ("" if metered else " — shorten the exposure" if sat > 5
                  else " — lengthen the exposure" if frame.max() < 400 else "")
        ms = self.exposure_ms.value() if exposure_s is None else exposure_s * 1000
        how = ("metered as the capture meters" if metered else "capture meters its own exposure"
               if self.auto_exposure.isChecked() else "the set exposure")
        f_number = getattr(self.camera, "f_number", None)  # a lens the capture sets (the virtual camera's)
        at = f"{ms:.3g} ms" + (f", f/{f_number:g}" if f_number else "")
        if stop is not None and stop.f_number != stop.start_f_number:
            at += f" (stopped down from f/{stop.start_f_number:g}, as the capture will for this pattern)"
        if stop is not None and stop.clipped_images:
            advice = " — clips even at the smallest stop: lower the gain or add a neutral-density filter"
        self._say(f"preview at {at}: max {float(frame.max()):.0f} of 4095 "
                  f"counts, {sat:.1f} % saturated{advice} ({how})")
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
        if holds_session(folder):
            self._ask_about(folder)  # never a silent resume: a new sample must not land in it
            return
        self._stop_asking()
        self.ctx.settings.set("exposure_ms", self.exposure_ms.value())
        self.ctx.settings.set("brackets", self.brackets.value())
        self.ctx.settings.set("validation_photos", self.validation_photos.value())
        self.with_camera(lambda camera: self._create_and_run(folder, camera))

    def _ask_about(self, folder: Path) -> None:
        """Say what the folder holds and offer a new session under the next free name, or, for an
        unfinished session, to finish it with its own camera and sample."""
        try:
            session = need_attr("pipeline.acquisition.session", "Session", "Capture sessions").open(folder)
        except Exception as exc:
            self.ctx.sink.report(exc, "Opening the session")
            return
        done, total = len(session.completed()), session.num_images
        new_name = next_free_name(self.root(), folder.name)
        spec, own = self.camera_picker.value(), session_camera_spec(session)
        if session.complete:
            text = (f"<b>This name is taken.</b> {folder.name} is a complete session ({total} photographs, "
                    f"{session_sample(session)}); a new capture goes into a new session.")
        else:
            text = (f"<b>This name is taken.</b> {folder.name} holds an unfinished session ({done} of "
                    f"{total} photographs, {session_sample(session)}).")
            if own is not None and own != spec:
                text += f" The camera is now set to {spec.partition(':')[2]}."
            elif own is None:
                text += " Resume only with the same sample in the rig."
        self.ask_label.setText(text)
        self.ask_new.setText(f"Capture into {new_name}")
        self.ask_resume.setText(f"Resume {folder.name}")
        self.ask_resume.setVisible(not session.complete)
        self.ask_box.setVisible(True)
        self._asked = (folder, session, new_name)

    def _stop_asking(self) -> None:
        self.ask_box.setVisible(False)
        self._asked = None

    def _start_under_next_name(self) -> None:
        if self._asked is None:
            return
        self.name_edit.setText(self._asked[2])
        self._stop_asking()
        self.start()

    def _resume_asked(self) -> None:
        """Finish the unfinished session with the camera and binning it was taken with."""
        if self._asked is None:
            return
        folder, session, _new = self._asked
        self._stop_asking()
        own = session_camera_spec(session)
        if own is not None:
            self.camera_picker.select(own)
        binning = (session.manifest.get("camera") or {}).get("binning")
        if isinstance(binning, int) and self.binning.minimum() <= binning <= self.binning.maximum():
            self.binning.setValue(binning)
        self.open_session(folder)
        self.resume()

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
            self._move_name_on(Path(folder))
        else:
            self.mark(StepState.ATTENTION, f"{done} of {total} photographs — Resume to finish")
        self.progress.setRange(0, max(1, total))
        self.progress.setValue(done)
        self._say(f"{Path(folder).name}: {done} of {total} photographs — "
                  + ("complete" if session.complete else "Resume to finish"))
        self._buttons()

    def _fill_stack(self, session) -> None:
        # One entry per pattern: a resumed or re-verified capture can report an image that
        # is already listed (the entries load from disk, so the newest file is shown).
        self._stacked = set(session.completed())
        items = [(pattern_name(session, i), (lambda i=i: session.image(i))) for i in sorted(self._stacked)]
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
        self._status = self.progress.text()
        self.mark(StepState.RUNNING, "capturing")
        self.worker = self.ctx.run("capture", capture_job, session, camera, self.state.client,
                                   self._bracket(), create, self.validation_photos.value(),
                                   on_yield=self._event, on_return=self._done,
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
        if isinstance(event, PatternsOnDevice):
            self._patterns_on_device(event.patterns)
            return
        if isinstance(event, Photograph):
            self._show_photograph(event)
            return
        self._report(event.done, event.total, event.message)

    def _show_photograph(self, photo: Photograph) -> None:
        """The new photograph in the stack (already read on the worker), once per pattern."""
        if photo.index in self._stacked:
            return
        session = self.session
        self._stacked.add(photo.index)
        self.stack.append(pattern_name(session, photo.index), lambda i=photo.index: session.image(i),
                          preloaded=photo.image)

    def _patterns_on_device(self, patterns: np.ndarray) -> None:
        """``run_capture`` uploads the session's patterns itself: the Patterns step follows. A set
        larger than the slots is uploaded in groups, so the device ends with another group."""
        client = self.state.client
        if client is not None:
            self.state.set_device_patterns(patterns if len(patterns) <= client.device_info.slots else None)

    def _done(self, folder) -> None:
        from pipeline.acquisition.clipping import clipped_records

        log.info("capture complete: %s", folder)
        # the capture's last line, already shown, says what was clipped and what to do
        clipped = clipped_records(self.session)
        if clipped:
            log.warning("%s: highlights clipped in %d of %d images", folder, len(clipped),
                        self.session.num_images)
        note = " — highlights clipped: see the capture's last line" if clipped else ""
        stop = self.session.manifest.get("aperture") or {}  # said when the capture had to stop down
        if stop.get("mode") == "auto" and stop["f_number"] != stop.get("start_f_number"):
            note = f" at f/{stop['f_number']:g}, stopped down" + note
        self.mark(StepState.DONE, f"{self.session.num_images} photographs{note}")
        self._move_name_on(Path(folder))

    def _cancelled(self) -> None:
        done = len(self.session.completed()) if self.session else 0
        total = self.session.num_images if self.session else 0
        self._say(f"cancelled: {done} of {total} photographs kept — Resume to finish")
        self.mark(StepState.ATTENTION, f"cancelled at {done} of {total} — Resume to finish")

    def _finished(self) -> None:
        self.worker = None
        self._buttons()

    def pause(self) -> None:
        if self.worker is not None:
            self.worker.pause()
            self._say("paused after the photograph in progress — Resume continues")
            self.mark(StepState.ATTENTION, "paused")
            self._buttons()

    def cancel(self) -> None:
        if self.worker is not None:
            self.worker.cancel()

    def shutdown(self) -> None:
        if self.worker is not None:
            self.worker.cancel()
