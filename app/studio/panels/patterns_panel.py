"""Step 3, Patterns: load a model or train one (live L_auto), look at the patterns, upload them."""

from __future__ import annotations

import logging
import time
from pathlib import Path

from PySide6.QtCore import Qt
from PySide6.QtWidgets import (
    QComboBox,
    QFileDialog,
    QGroupBox,
    QHBoxLayout,
    QLabel,
    QPushButton,
    QSpinBox,
    QSplitter,
    QVBoxLayout,
    QWidget,
)

from app.studio.panels.base import Panel, ProgressWithEta
from app.studio.parts import need_attr
from app.studio.rig_kind import is_calibrated
from app.studio.session_state import Step, StepState
from app.studio.wrapping import breakable_html
from pipeline.errors import LumistageError
from widgets.loss_plot import LossPlot
from widgets.pattern_gallery import PatternGallery

log = logging.getLogger("lumistage.studio.patterns")

SHIPPED = ("mini-16", "mini-16-pca", "kang2018-32", "kang2018-32-pca")  # resources/models/


def load_models(_token, name: str, rig):
    """Worker job: the model, and its PCA baseline when one is shipped beside it."""
    load_model = need_attr("pipeline.ldae.modelio", "load_model", "Loading a model")
    model = load_model(name, rig)
    baseline = None
    if model.kind != "pca":
        folder = Path(str(model.path))
        beside = folder.with_name(folder.name + "-pca")
        for candidate in (beside, f"{name}-pca"):
            if isinstance(candidate, Path) and not candidate.exists():
                continue
            try:
                baseline = load_model(str(candidate), rig)
                break
            except LumistageError:  # no usable baseline: the gallery shows the learned patterns alone
                continue
    return model, baseline


def train_job(token, run: Path, rig, patterns: int, steps: int):
    """Worker job: ``pipeline.ldae.train.train`` as a generator; each event is a progress report."""
    train = need_attr("pipeline.ldae.train", "train", "Training a model")
    config_cls = need_attr("pipeline.ldae.config", "TrainConfig", "Training a model")
    config = config_cls(rig=rig.path or rig.name, num_patterns=patterns, steps=steps,
                        report_every=max(1, min(100, steps // 50)),
                        validate_every=max(1, min(2000, steps // 5)),
                        checkpoint_every=max(1, min(2000, steps // 5)),
                        validation_size=min(10_000, max(1000, steps)), device="auto")
    yield from train(run, config, resume=(run / "checkpoint" / "state.json").exists(),
                     cancel=token.cancelled, rig=rig)
    return run / "model"


def shipped_rig_name(name: str) -> str | None:
    """The rig a shipped model was made for, from its model.json (None where it cannot be read)."""
    from pipeline.ldae.modelio import read_sidecar, resolve_model_path

    try:
        return str(read_sidecar(resolve_model_path(name))["rig"]["name"])
    except (LumistageError, OSError):
        return None


def model_name(model) -> str:
    """A model's name for people: its folder, or the training run's folder for a run's model/."""
    return model_name_of_folder(Path(str(model.path)))


def model_name_of_folder(folder: Path) -> str:
    return folder.parent.name if folder.name == "model" else folder.name


class PatternsPanel(Panel):
    step = Step.PATTERNS
    title = "3. Patterns"
    help_text = ("Load the lighting patterns: the shipped model <b>mini-16</b> fits the mini rig, "
                 "<b>kang2018-32</b> the paper's 10,240-LED kang2018 rig. "
                 "Or train a new model for this rig (the curve shows L_auto falling). Then "
                 "<b>Upload to device</b>: every pattern is written to the controller and read back.")

    def __init__(self, ctx, parent=None) -> None:
        super().__init__(ctx, parent)
        self.baseline = None
        self.model_combo = QComboBox()
        for name in SHIPPED:
            self.model_combo.addItem(name, name)
        self.model_combo.setToolTip("A shipped model, or a model folder (Browse)")
        remembered = ctx.settings.get("model")
        if self.model_combo.findData(remembered) < 0 and Path(remembered).is_dir():
            self.model_combo.addItem(model_name_of_folder(Path(remembered)), remembered)
        self.model_combo.setCurrentIndex(max(0, self.model_combo.findData(remembered)))
        self.browse_button = QPushButton("Model folder…")
        self.load_button = QPushButton("Load model")
        self.load_button.setToolTip("Load the patterns and decoder; refuses a model made for another rig")
        self.model_label = QLabel("no model loaded")
        self.model_label.setWordWrap(True)
        self.upload_button = QPushButton("Upload to device")
        self.upload_button.setToolTip("Write every 8-bit pattern to the controller and verify its CRC-32")
        self.upload_button.setEnabled(False)
        self.upload_progress = ProgressWithEta()
        self.train_patterns = QSpinBox()
        self.train_patterns.setRange(1, 256)
        self.train_patterns.setValue(16)
        self.train_patterns.setToolTip("Number of lighting patterns (#) to learn")
        self.train_steps = QSpinBox()
        self.train_steps.setRange(10, 1_000_000)
        self.train_steps.setSingleStep(1000)
        self.train_steps.setValue(20_000)
        self.train_steps.setToolTip("Training steps (the paper: 300,000; a CPU does a few hundred a second "
                                    "on mini)")
        self.train_button = QPushButton("Train")
        self.train_cancel = QPushButton("Stop")
        self.train_cancel.setToolTip("Stop training; a checkpoint is written so it can resume")
        self.train_cancel.setEnabled(False)
        self.train_progress = ProgressWithEta()
        self.loss_plot = LossPlot(title="L_auto while training")
        self.loss_plot.setMinimumHeight(120)  # the panel fits a 700 px high window
        self.gallery = PatternGallery(thumb_width=200)
        self.train_worker = None
        self._loads = 0  # the number of the latest load: an older one's result is dropped
        self._remembered_tried = False

        load_box = QGroupBox("Model")
        lb = QVBoxLayout(load_box)
        r = QHBoxLayout()
        r.addWidget(self.model_combo, 1)
        r.addWidget(self.browse_button)
        r.addWidget(self.load_button)
        lb.addLayout(r)
        lb.addWidget(self.model_label)
        lb.addWidget(self.upload_button, 0, Qt.AlignmentFlag.AlignLeft)
        lb.addWidget(self.upload_progress)
        train_box = QGroupBox("Train a new model")
        tb = QVBoxLayout(train_box)
        r3 = QHBoxLayout()
        r3.addWidget(QLabel("patterns"))
        r3.addWidget(self.train_patterns)
        r3.addWidget(QLabel("steps"))
        r3.addWidget(self.train_steps)
        r3.addWidget(self.train_button)
        r3.addWidget(self.train_cancel)
        tb.addLayout(r3)
        tb.addWidget(self.train_progress)
        tb.addWidget(self.loss_plot, 1)
        left = QWidget()
        ll = QVBoxLayout(left)
        ll.setContentsMargins(0, 0, 0, 0)
        ll.addWidget(load_box)
        ll.addWidget(train_box, 1)
        split = QSplitter()
        split.addWidget(left)
        split.addWidget(self.gallery)
        split.setSizes([430, 600])  # the gallery's two columns in view, not squeezed by the plot
        split.setStretchFactor(1, 1)
        self.body.addWidget(split, 1)

        self.browse_button.clicked.connect(self._browse)
        self.load_button.clicked.connect(lambda: self.load(self.model_combo.currentData()))
        self.upload_button.clicked.connect(self.upload)
        self.train_button.clicked.connect(self.start_training)
        self.train_cancel.clicked.connect(self.stop_training)
        self.state.device_changed.connect(lambda _c: self._device_changed())
        self.state.device_patterns_changed.connect(self._follow_device)
        self.state.rig_changed.connect(self._rig_changed)

    def _enable(self) -> None:
        self.upload_button.setEnabled(self.state.model is not None and self.state.client is not None)

    def _device_changed(self) -> None:
        self._enable()
        self._follow_device()

    def _follow_device(self, force: bool = False) -> None:
        """The step's mark from what the controller holds: done only while the loaded model's
        patterns are verified on it. A running load, upload or training keeps its own mark."""
        model = self.state.model
        if model is None or (not force and self.state.step_state(Step.PATTERNS) == StepState.RUNNING):
            return
        name, n = model_name(model), model.num_patterns
        if self.state.client is None:
            self.mark(StepState.ATTENTION, f"{name} loaded — connect the device (step 1), then upload")
        elif self.state.patterns_uploaded:
            self.mark(StepState.DONE, f"{n} patterns on the device")
        else:
            self.mark(StepState.ATTENTION, f"{name} loaded — upload to the device")

    def _rig_changed(self, rig) -> None:
        model = self.state.model
        if model is not None and model.rig_hash != rig.hash:
            why = model.rig_mismatch(rig) if hasattr(model, "rig_mismatch") else None
            self.state.set_model(None)
            self.gallery.set_patterns(rig, {})
            self.model_label.setText("no model loaded (the rig changed)")
            if why and is_calibrated(rig):
                # a nominal-rig model and a calibrated rig: say what is needed now, not at capture
                self.show_notice(breakable_html(f"{model_name(model)} was unloaded — {why}"), "warning")
                self.mark(StepState.ATTENTION, "the model is for the nominal rig — train one for the "
                          "calibrated rig")
            else:
                self.mark(StepState.ATTENTION, "load a model for this rig")
        if self.state.model is None:  # the picker offers what fits the rig, not the last rig's model
            self._offer_model_for(rig)
        if not self._remembered_tried and self.state.model is None:
            self._remembered_tried = True
            self.load(self.ctx.settings.get("model"), remembered=True)

    def _choose(self, key: str, label: str) -> None:
        """Make ``key`` (a shipped model's name or a model folder) the picker's choice, adding it
        if it is not listed."""
        i = self.model_combo.findData(key)
        if i < 0:
            self.model_combo.addItem(label, key)
            i = self.model_combo.count() - 1
        self.model_combo.setCurrentIndex(i)

    def _offer_model_for(self, rig) -> None:
        """With no model loaded, pick a shipped model made for ``rig`` unless the choice is one."""
        current = self.model_combo.currentData()
        if current in SHIPPED and shipped_rig_name(current) == rig.name:
            return
        for name in SHIPPED:
            if shipped_rig_name(name) == rig.name:
                self._choose(name, name)
                return

    def _browse(self) -> None:
        folder = QFileDialog.getExistingDirectory(self, "Model folder")
        if folder:
            self._choose(folder, Path(folder).name)

    # -- load --------------------------------------------------------------------------
    def load(self, name: str, remembered: bool = False) -> None:
        """Load a model on a worker. ``remembered``: the last session's model, reloaded at start;
        a failure then only goes to the log and the step's note (the user asked for nothing)."""
        rig = self.state.rig
        if rig is None:
            self.show_notice("Load a rig first (step 1).")
            return
        self._loads += 1
        number = self._loads
        self.load_button.setEnabled(False)
        self.mark(StepState.RUNNING, f"loading {name}")

        def failed(_exc: BaseException) -> None:
            if number == self._loads:
                self.mark(StepState.ATTENTION, f"the last model, {Path(name).name}, could not be loaded"
                          if remembered else "the model could not be loaded")

        self.ctx.run("load model", load_models, name, rig,
                     on_return=lambda result: self._loaded(result, number), on_error=failed,
                     on_finish=lambda: self.load_button.setEnabled(not self.ctx.pool.busy("load model")),
                     context=f"Loading model {name}", report=not remembered)

    def _loaded(self, result, number: int | None = None) -> None:
        model, baseline = result
        if number is not None and number != self._loads:
            return  # a newer load was asked for: its result is the one to show
        rig = self.state.rig
        if rig is None or model.rig_hash != rig.hash:
            self.mark(StepState.ATTENTION, "load a model for this rig")  # the rig changed meanwhile
            return
        self.baseline = baseline
        self.state.set_model(model)
        name = model_name(model)
        key = name if name in SHIPPED else str(model.path)  # how the picker and the settings name it
        self._choose(key, name)  # the picker shows what is loaded
        self.ctx.settings.set("model", key)
        metrics = model.sidecar.get("metrics", {}) if hasattr(model, "sidecar") else {}
        val = metrics.get("val_l_auto_uint8")
        self.model_label.setText(
            f"<b>{model_name(model)}</b> ({getattr(model, 'kind', 'ldae')}): {model.num_patterns} "
            f"patterns for rig {model.rig_name}, {model.num_leds} LEDs"
            + (f"; validation L_auto (8-bit) {val:.4f}" if isinstance(val, float) else "")
            + f"<br><small>{model.path} — sha256 {model.sha256[:12]}</small>")
        columns = {f"learned ({model_name(model)})": (self._float(model), model.patterns_uint8())}
        if baseline is not None:
            columns[f"PCA ({model_name(baseline)})"] = (self._float(baseline),
                                                                 baseline.patterns_uint8())
        self.gallery.set_patterns(self.state.rig, columns)
        self.show_notice("" if baseline is not None else
                         "No PCA baseline beside this model, so the learned patterns are shown alone.",
                         "info")
        self._enable()
        log.info("model %s loaded (%d patterns)", model.path, model.num_patterns)
        self._follow_device(force=True)

    @staticmethod
    def _float(model):
        return model.patterns_float() if hasattr(model, "patterns_float") else None

    # -- upload ------------------------------------------------------------------------
    def upload(self) -> None:
        model, client = self.state.model, self.state.client
        if model is None or client is None:
            return
        patterns = model.patterns_uint8()
        self.upload_button.setEnabled(False)
        self.upload_progress.begin(len(patterns), "uploading")
        self.mark(StepState.RUNNING, "uploading patterns")

        def job(token):
            client.upload_and_verify(patterns, progress=token.progress)
            return patterns

        def progress(value) -> None:
            if isinstance(value, tuple) and len(value) >= 2:
                self.upload_progress.report(int(value[0]), int(value[1]), "uploaded and verified")

        def failed(_exc: BaseException) -> None:
            self.state.set_device_patterns(None)  # some slots may hold new bytes, some old
            self.mark(StepState.ATTENTION, "upload failed")

        self.ctx.run("upload patterns", job, on_yield=progress, on_return=self._uploaded,
                     on_error=failed, on_finish=self._enable, context="Uploading the patterns")

    def _uploaded(self, patterns) -> None:
        n = len(patterns)
        self.upload_progress.report(n, n, "all verified")
        log.info("%d patterns uploaded and verified", n)
        self.mark(StepState.DONE, f"{n} patterns on the device")
        self.state.set_device_patterns(patterns)  # then the mark follows the device from here on

    # -- training ----------------------------------------------------------------------
    def start_training(self) -> None:
        rig = self.state.rig
        if rig is None:
            self.show_notice("Load a rig first (step 1).")
            return
        n, steps = self.train_patterns.value(), self.train_steps.value()
        root = Path(self.ctx.settings.get("sessions_root")) / "training"
        run = root / f"{rig.name}-{n}-{time.strftime('%Y%m%d-%H%M%S')}"
        self.loss_plot.clear()
        self.train_progress.begin(steps, "training")
        self.train_button.setEnabled(False)
        self.train_cancel.setEnabled(True)
        self.mark(StepState.RUNNING, f"training {n} patterns")
        log.info("training %d patterns for %s in %s", n, rig.name, run)
        self.train_worker = self.ctx.run("train", train_job, run, rig, n, steps,
                                         on_yield=self._train_event, on_return=self._trained,
                                         on_cancel=lambda: self.mark(StepState.ATTENTION,
                                                                     "training stopped"),
                                         on_error=lambda _e: self.mark(StepState.ATTENTION,
                                                                       "training failed"),
                                         on_finish=self._train_finished, context="Training")

    def _train_event(self, event) -> None:
        kind = getattr(event, "kind", "")
        if kind == "progress":
            self.loss_plot.add_point(event.step, event.l_auto, "train")
            self.train_progress.report(event.step, event.total, f"L_auto {event.l_auto:.4f}")
        elif kind == "validation":
            self.loss_plot.add_point(event.step, event.l_auto, "validation")
            log.info("%s", event.message)

    def _trained(self, model_folder: Path) -> None:
        log.info("training done: %s", model_folder)
        self._choose(str(model_folder), Path(model_folder).parent.name)
        self.load(str(model_folder))

    def stop_training(self) -> None:
        if self.train_worker is not None:
            self.train_worker.cancel()

    def _train_finished(self) -> None:
        self.train_button.setEnabled(True)
        self.train_cancel.setEnabled(False)
        self.train_worker = None
