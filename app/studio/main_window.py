"""The studio's main window: the steps in order, the current session, the log and the errors.

Left: the step list (state of each step at a glance). Centre: the current step's panel.
Top: the session's name and folder, and the last error (one readable line, dismissable).
Bottom: the log panel. The window owns the worker pool and waits for it on quit.
"""

from __future__ import annotations

import html
import importlib
import logging
from pathlib import Path

from PySide6.QtCore import Qt, QTimer
from PySide6.QtGui import QAction, QCloseEvent, QKeySequence
from PySide6.QtWidgets import (
    QDockWidget,
    QFileDialog,
    QHBoxLayout,
    QLabel,
    QMainWindow,
    QMenu,
    QPushButton,
    QSplitter,
    QVBoxLayout,
    QWidget,
)

from app.studio.context import StudioContext
from app.studio.errors import ErrorReport, ErrorSink
from app.studio.focus import FocusKeeper
from app.studio.log_panel import LogPanel, file_handler
from app.studio.panels.base import Panel
from app.studio.session_state import STEPS, Step, StudioState
from app.studio.settings import Settings
from app.studio.workers import WorkerPool
from app.studio.wrapping import breakable_html
from widgets.page_stack import PageStack
from widgets.step_list import StepList

log = logging.getLogger("lumistage.studio")
LOGGERS = ("lumistage", "pipeline")  # the studio's and the pipeline's loggers


# Imported before the window opens (``preload``, behind a splash screen), and again, for a window
# made without it (tests), on a worker right after it opens: importing torch and the pipeline
# stages takes seconds, much of it in C code that holds the GIL (loading torch's libraries,
# numba's caches), so doing it while the window is up stalled the GUI thread for 0.3-1 s at a
# time (docs/studio.md), and doing it during the first capture or reconstruction would hold the
# interpreter (and its import lock) while the user watches a progress bar.
# The list is what a self-test run imported after its window opened (each an extension module's
# load, or scipy's and numba's registries, holding the GIL for tens of ms): the device client
# and virtual rig, calibration, the fitter's scipy parts, the model's weights reader, EXR.
WARM_UP_MODULES = ("torch", "cv2", "scipy.linalg", "scipy.optimize", "scipy.ndimage", "OpenEXR",
                   "safetensors.torch", "pipeline.physics.lumitexel", "pipeline.ldae.modelio",
                   "pipeline.device.client", "pipeline.device.virtual", "pipeline.calibration.charuco",
                   "pipeline.physics.colorchecker", "pipeline.acquisition.capture",
                   "pipeline.acquisition.virtual_camera", "pipeline.acquisition.genicam_camera",
                   "pipeline.reconstruct", "pipeline.fit.confidence", "pipeline.validation.report",
                   "pipeline.maps.render", "pipeline.maps.metrics", "pipeline.maps.colormaps",
                   "pipeline.export", "pipeline.export.gltf")
FIT_KERNELS = "pipeline.fit.warmup"  # numba's compiled kernels: loading them from the cache is C work too


_kernels_warm = False


def _warm_fit_kernels() -> None:
    """Once a process: later calls would only fit the warm-up's points again."""
    global _kernels_warm
    from app.studio.parts import has_part

    if not _kernels_warm and has_part(FIT_KERNELS):
        importlib.import_module(FIT_KERNELS).warm_up()
        _kernels_warm = True


def warm_up(token) -> list[str]:
    """Worker job: import the heavy pipeline modules; returns those this build lacks."""

    from app.studio.parts import has_part

    missing = []
    for name in WARM_UP_MODULES:
        token.checkpoint()
        if has_part(name):
            importlib.import_module(name)
        else:
            missing.append(name)
    token.checkpoint()
    _warm_fit_kernels()
    return missing


def preload(say=None) -> None:
    """Import the heavy pipeline modules now, on the calling (GUI) thread, before any window is up;
    ``say(text)`` is told each one (a splash screen's message)."""
    import importlib

    from app.studio.parts import has_part

    for name in WARM_UP_MODULES:
        if has_part(name):
            if say is not None:
                say(f"loading {name}…")
            importlib.import_module(name)
    if say is not None:
        say("loading the fitting kernels…")
    _warm_fit_kernels()


def maps_name(folder: Path) -> str:
    """A maps folder for people: ``session/maps`` when it is a session's ``maps``."""
    folder = Path(folder)
    return f"{folder.parent.name}/{folder.name}" if folder.name == "maps" else folder.name


def build_panels(ctx: StudioContext) -> dict[Step, Panel]:
    from app.studio.panels.calibrate_panel import CalibratePanel
    from app.studio.panels.capture_panel import CapturePanel
    from app.studio.panels.export_panel import ExportPanel
    from app.studio.panels.patterns_panel import PatternsPanel
    from app.studio.panels.preview_panel import PreviewPanel
    from app.studio.panels.reconstruct_panel import ReconstructPanel
    from app.studio.panels.rig_panel import RigPanel

    classes = (RigPanel, CalibratePanel, PatternsPanel, CapturePanel, ReconstructPanel,
               PreviewPanel, ExportPanel)
    return {cls.step: cls(ctx) for cls in classes}


ARTIST_STEPS = (Step.PREVIEW, Step.EXPORT)  # what `lumistage open MAPS` shows: no rig, no capture


class MainWindow(QMainWindow):
    """``maps``: open this maps folder for an artist (``lumistage open``): only Preview and Export,
    no rig loaded and nothing connected, until View ▸ All steps."""

    def __init__(self, settings: Settings | None = None, connect_virtual: bool = True,
                 install_hooks: bool = True, log_to_file: bool = True, maps: Path | None = None) -> None:
        super().__init__()
        self.artist = maps is not None
        self._shown_error: ErrorReport | None = None
        self._remembered: Path | None = None  # the session last added to Recent sessions
        self.settings = settings or Settings()
        self.sink = ErrorSink(self)
        self.state = StudioState(self)
        self.pool = WorkerPool(self)
        self.ctx = StudioContext(self.state, self.pool, self.sink, self.settings)
        self._hooks = install_hooks
        if install_hooks:
            self.sink.install()
        self.log_panel = LogPanel()
        self._log_handlers = [self.log_panel.handler]
        if log_to_file:
            try:
                self._log_handlers.append(file_handler())
            except OSError as exc:
                log.warning("no log file: %s", exc)
        for name in LOGGERS:
            logger = logging.getLogger(name)
            logger.setLevel(logging.INFO)
            logger.propagate = False  # the panel and the file have it; no copy on the terminal
            for h in self._log_handlers:
                logger.addHandler(h)

        # header: session and the last error
        self.session_label = QLabel()
        self.session_label.setTextInteractionFlags(Qt.TextInteractionFlag.TextSelectableByMouse)
        self.session_label.setWordWrap(True)  # a long session path must not widen the window
        self.jobs_label = QLabel("")
        self.error_label = QLabel("")
        self.error_label.setWordWrap(True)
        self.error_label.setStyleSheet("QLabel { background: #8a1010; color: white; padding: 6px; "
                                       "border-radius: 4px; }")
        self.error_dismiss = QPushButton("Dismiss")
        self.error_dismiss.setToolTip("Hide this message (it stays in the log)")
        self.error_dismiss.clicked.connect(self.dismiss_error)
        self.error_box = QWidget()
        eb = QHBoxLayout(self.error_box)
        eb.setContentsMargins(0, 0, 0, 0)
        eb.addWidget(self.error_label, 1)
        eb.addWidget(self.error_dismiss)
        self.error_box.setVisible(False)
        header = QWidget()
        hl = QVBoxLayout(header)
        hl.setContentsMargins(6, 4, 6, 0)
        top = QHBoxLayout()
        top.addWidget(self.session_label, 1)
        top.addWidget(self.jobs_label)
        hl.addLayout(top)
        hl.addWidget(self.error_box)

        # steps and panels
        self.step_list = StepList([s.value for s in STEPS])
        self.stack = PageStack()
        self.panels = build_panels(self.ctx)
        for i, step in enumerate(STEPS):
            panel = self.panels[step]
            self.stack.addWidget(panel)
            if i + 1 < len(STEPS):
                nxt = STEPS[i + 1]
                panel.next_button.setText(f"Next: {i + 2}. {nxt.value} ▸")
                panel.next_button.setVisible(True)
                panel.next_button.clicked.connect(lambda _c=False, s=nxt: self.show_step(s))
        self.step_list.step_selected.connect(self._select_index)
        split = QSplitter()
        split.addWidget(self.step_list)
        split.addWidget(self.stack)
        split.setStretchFactor(1, 1)
        central = QWidget()
        cl = QVBoxLayout(central)
        cl.setContentsMargins(0, 0, 0, 0)
        cl.addWidget(header)
        cl.addWidget(split, 1)
        self.setCentralWidget(central)
        dock = QDockWidget("Log", self)
        dock.setObjectName("log")
        dock.setWidget(self.log_panel)
        dock.setFeatures(QDockWidget.DockWidgetFeature.DockWidgetClosable
                         | QDockWidget.DockWidgetFeature.DockWidgetMovable
                         | QDockWidget.DockWidgetFeature.DockWidgetFloatable)
        self.addDockWidget(Qt.DockWidgetArea.BottomDockWidgetArea, dock)
        self.log_dock = dock
        self.resizeDocks([dock], [150], Qt.Orientation.Vertical)

        self.state.step_changed.connect(self._step_changed)
        self.state.session_changed.connect(lambda _f: self._update_session())
        self.state.maps_changed.connect(lambda _f: self._update_session())
        self.sink.reported.connect(self.show_error)
        self.sink.resolved.connect(self._resolved)
        self.pool.active_changed.connect(self._jobs_changed)
        self.focus_keeper = FocusKeeper(park=self.step_list, parent=self)
        self._build_menus()
        self._update_session()
        self.setAcceptDrops(True)  # a session or maps folder dropped on the window opens
        self.resize(1280, 900)
        geometry = self.settings.get("geometry")
        if geometry:
            self.restoreGeometry(geometry)
        self.statusBar().showMessage("ready")
        self.ctx.run("warm-up", warm_up, on_return=self._warmed_up, context="Starting")
        if self.artist:
            self._show_steps(ARTIST_STEPS)
            self.show_step(Step.PREVIEW)
            QTimer.singleShot(0, self, lambda: self.open_maps(Path(maps)))
            return
        self.step_list.setCurrentRow(0)
        self._start_rig(connect_virtual)

    def _start_rig(self, connect_virtual: bool) -> None:
        """Start on the remembered rig, connected to the virtual rig by default."""
        rig_panel = self.panels[Step.RIG]
        QTimer.singleShot(0, self, lambda: rig_panel.select_rig(self.settings.get("rig")))
        if connect_virtual and self.settings.get("device_url") == "virtual":
            QTimer.singleShot(0, rig_panel.connect_device)

    def _show_steps(self, steps: tuple[Step, ...]) -> None:
        for i, step in enumerate(STEPS):
            self.step_list.setRowHidden(i, step not in steps)
            self.step_actions[step].setEnabled(step in steps)

    def show_all_steps(self) -> None:
        """Leave the artist's view: every step, and the remembered rig (nothing is connected)."""
        if not self.artist:
            return
        self.artist = False
        self._show_steps(STEPS)
        self.all_steps_action.setEnabled(False)
        if self.state.rig is None:
            self._start_rig(connect_virtual=False)
        self._update_session()

    # -- menus and shortcuts -----------------------------------------------------------
    def _build_menus(self) -> None:
        file_menu = self.menuBar().addMenu("&File")
        self.recent_menu = None
        for text, key, slot, tip in (
            ("&New session…", QKeySequence.StandardKey.New, self.new_session,
             "Choose a folder for a new capture session"),
            ("&Open session…", QKeySequence.StandardKey.Open, self.open_session_dialog,
             "Open an existing capture session folder"),
            ("Open &maps…", QKeySequence("Ctrl+Shift+O"), self.open_maps_dialog,
             "Open an SVBRDF maps folder straight into Preview"),
        ):
            action = QAction(text, self)
            action.setShortcut(key)
            action.setStatusTip(tip)
            action.triggered.connect(slot)
            file_menu.addAction(action)
        self.recent_menu = file_menu.addMenu("Recent sessions")
        self._fill_recent()
        file_menu.addSeparator()
        quit_action = QAction("&Quit", self)
        # the platform's Quit keys, and Ctrl+Q where it names none (Windows; Qt's offscreen platform)
        quit_keys = QKeySequence.keyBindings(QKeySequence.StandardKey.Quit) or [QKeySequence("Ctrl+Q")]
        quit_action.setShortcuts(quit_keys)
        quit_action.triggered.connect(self.close)
        file_menu.addAction(quit_action)
        step_menu = self.menuBar().addMenu("&Steps")
        self.step_actions: dict[Step, QAction] = {}
        for i, step in enumerate(STEPS):
            action = QAction(f"&{i + 1} {step.value}", self)
            action.setShortcut(QKeySequence(f"Ctrl+{i + 1}"))
            action.triggered.connect(lambda _c=False, s=step: self.show_step(s))
            step_menu.addAction(action)
            self.addAction(action)
            self.step_actions[step] = action
        cancel = QAction("Cancel running jobs", self)
        cancel.setShortcut(QKeySequence("Ctrl+."))
        cancel.setStatusTip("Ask every running job to stop at its next step")
        cancel.triggered.connect(self.pool.cancel_all)
        step_menu.addSeparator()
        step_menu.addAction(cancel)
        view_menu = self.menuBar().addMenu("&View")
        self.log_action = self.log_dock.toggleViewAction()
        self.log_action.setStatusTip("Show or hide the log")
        view_menu.addAction(self.log_action)
        self.all_steps_action = QAction("&All steps (rig, calibration, capture)", self)
        self.all_steps_action.setStatusTip("Show the technician's steps too")
        self.all_steps_action.triggered.connect(self.show_all_steps)
        self.all_steps_action.setEnabled(self.artist)
        view_menu.addAction(self.all_steps_action)
        help_menu = self.menuBar().addMenu("&Help")
        shortcuts = QAction("&Keyboard shortcuts", self)
        shortcuts.setShortcut(QKeySequence("F1"))
        shortcuts.setStatusTip("Every keyboard shortcut of the studio")
        shortcuts.triggered.connect(self.show_shortcuts)
        help_menu.addAction(shortcuts)
        self.shortcuts_action = shortcuts
        self._shortcuts_window: QWidget | None = None

    def shortcut_rows(self) -> list[tuple[str, str]]:
        """(keys, what) of every action with a shortcut, read from the actions themselves."""
        rows = []
        for menu in self.menuBar().findChildren(QMenu):
            for action in menu.actions():
                keys = action.shortcut().toString(QKeySequence.SequenceFormat.NativeText)
                if keys and not action.isSeparator():
                    rows.append((keys, f"{menu.title().replace('&', '')} ▸ {action.text().replace('&', '')}"))
        rows += [("drag in the viewport", "Preview: move the light (right-drag or Shift+drag: orbit)"),
                 ("wheel / Ctrl+wheel", "Preview: zoom / raise or lower the light"),
                 ("drop a folder", "on the window: open a session or a maps folder"),
                 ("drop an .exr or .hdr", "on the viewport: light the maps with it")]
        return list(dict.fromkeys(rows))

    def show_shortcuts(self) -> None:
        """A small window (not modal) listing the shortcuts."""
        if self._shortcuts_window is None:
            from PySide6.QtWidgets import QDialog

            win = QDialog(self)
            win.setWindowTitle("Keyboard shortcuts")
            lay = QVBoxLayout(win)
            rows = "".join(f"<tr><td><b>{html.escape(k)}</b></td><td>&nbsp;&nbsp;{html.escape(w)}</td></tr>"
                           for k, w in self.shortcut_rows())
            self.shortcuts_label = QLabel(f"<table>{rows}</table>")
            lay.addWidget(self.shortcuts_label)
            self._shortcuts_window = win
        self._shortcuts_window.show()
        self._shortcuts_window.raise_()

    # -- drag and drop: a session or maps folder dropped on the window -----------------
    def dragEnterEvent(self, event) -> None:
        if any(Path(u.toLocalFile()).is_dir() for u in event.mimeData().urls() if u.isLocalFile()):
            event.acceptProposedAction()

    def dropEvent(self, event) -> None:
        for url in event.mimeData().urls():
            if url.isLocalFile() and Path(url.toLocalFile()).is_dir():
                event.acceptProposedAction()
                self.open_dropped(Path(url.toLocalFile()))
                return

    def open_dropped(self, folder: Path) -> None:
        """A session (manifest.json) opens as a session, a maps folder (maps.json) in Preview."""
        from pipeline.errors import LumistageError

        if (folder / "manifest.json").exists():
            self.open_session(folder)
        elif (folder / "maps.json").exists():
            self.open_maps(folder)
        else:
            self.sink.report(LumistageError(f"{folder}: neither a session (manifest.json) nor a maps folder "
                                            "(maps.json)"), "Opening a dropped folder")

    def _fill_recent(self) -> None:
        self.recent_menu.clear()
        recent = self.settings.recent_sessions()
        for folder in recent:
            action = self.recent_menu.addAction(folder)
            action.triggered.connect(lambda _c=False, f=folder: self.open_session(Path(f)))
        self.recent_menu.setEnabled(bool(recent))

    # -- steps -------------------------------------------------------------------------
    def show_step(self, step: Step) -> None:
        self.step_list.setCurrentRow(STEPS.index(step))

    def _select_index(self, index: int) -> None:
        if 0 <= index < len(STEPS):
            self.stack.setCurrentIndex(index)

    def current_step(self) -> Step:
        return STEPS[self.stack.currentIndex()]

    def _step_changed(self, step: Step, state, note: str) -> None:
        self.step_list.set_state(STEPS.index(step), state.value, note)

    # -- session -----------------------------------------------------------------------
    def new_session(self) -> None:
        root = self.settings.get("sessions_root")
        folder = QFileDialog.getExistingDirectory(self, "Folder for the new session", root)
        if folder:
            self.panels[Step.CAPTURE].set_session_folder(Path(folder))
            self.show_step(Step.CAPTURE)

    def open_session_dialog(self) -> None:
        folder = QFileDialog.getExistingDirectory(self, "Open a session folder",
                                                  self.settings.get("sessions_root"))
        if folder:
            self.open_session(Path(folder))

    def open_session(self, folder: Path) -> None:
        self.show_all_steps()  # a session is a technician's: its capture and reconstruction
        self.panels[Step.CAPTURE].open_session(folder)

    def open_maps_dialog(self) -> None:
        folder = QFileDialog.getExistingDirectory(self, "Open an SVBRDF maps folder")
        if folder:
            self.open_maps(Path(folder))

    def open_maps(self, folder: Path) -> None:
        self.panels[Step.PREVIEW].open_maps(folder)
        self.show_step(Step.PREVIEW)

    def remember_session(self, folder: Path) -> None:
        self.settings.add_recent_session(folder)
        self._fill_recent()

    def _update_session(self) -> None:
        folder, maps = self.state.session_folder, self.state.maps_folder
        if folder is not None:
            self.session_label.setText(f"<b>Session:</b> {html.escape(folder.name)} &nbsp; "
                                       f"<small>{breakable_html(folder)}</small>")
            if folder != self._remembered:
                self._remembered = folder
                self.remember_session(folder)
            title = folder.name
        elif self.artist:
            self.session_label.setText(f"<b>Maps:</b> {html.escape(maps_name(maps))} &nbsp; "
                                       f"<small>{breakable_html(maps)}</small>"
                                       if maps is not None else "<b>Maps:</b> none open (File ▸ Open maps, "
                                       "Ctrl+Shift+O)")
            title = maps_name(maps) if maps is not None else ""
        else:
            self.session_label.setText("<b>Session:</b> none yet — it is created in step 4, Capture "
                                       "(or File ▸ Open session, Ctrl+O)")
            title = ""
        # The platform appends the application's display name ("… — Lumistage studio") itself.
        self.setWindowTitle(title)

    def _warmed_up(self, missing: list[str]) -> None:
        if missing:
            log.warning("this build lacks %s: the panels that need them say so", ", ".join(missing))

    # -- errors and jobs ---------------------------------------------------------------
    def show_error(self, rep: ErrorReport) -> None:
        """One place on screen (and the log): the error bar; the panels only say what to do."""
        self._shown_error = rep
        self.error_label.setText(f"<b>{rep.title}:</b> {rep.message}")
        self.error_label.setToolTip(rep.details[-3000:] if rep.details else rep.message)
        self.error_box.setVisible(True)

    def dismiss_error(self) -> None:
        self._shown_error = None
        self.error_box.setVisible(False)

    def _resolved(self, source: str) -> None:
        """A job that failed has worked since: its error no longer describes the studio."""
        if self._shown_error is not None and self._shown_error.source == source:
            self.dismiss_error()

    def _jobs_changed(self, n: int) -> None:
        names = ", ".join(sorted({w.name for w in self.pool.active}))
        self.jobs_label.setText(f"running: {names}" if n else "")

    # -- quit --------------------------------------------------------------------------
    def closeEvent(self, event: QCloseEvent) -> None:
        log.info("quitting: waiting for %d job(s)", len(self.pool.active))
        self.ctx.closed = True
        self.focus_keeper.detach()
        for panel in self.panels.values():
            panel.shutdown()
        self.pool.shutdown()
        self.state.disconnect_device()
        self.settings.set("geometry", self.saveGeometry())
        self.settings.sync()
        if self._hooks:
            self.sink.uninstall()
        for name in LOGGERS:
            logger = logging.getLogger(name)
            logger.propagate = True
            for h in self._log_handlers:
                logger.removeHandler(h)
        for h in self._log_handlers:
            if h is not self.log_panel.handler:
                h.close()
        super().closeEvent(event)
