"""Starting the studio: the QApplication, its names (for QSettings) and the main window."""

from __future__ import annotations

import logging
import sys

from PySide6.QtGui import QIcon
from PySide6.QtWidgets import QApplication

from pipeline.resources import resource_path

# Python hands the GIL over every 5 ms by default; the GUI thread re-takes it on every call
# into Qt, so while workers run Python code each event waits up to that long, several times.
# 1 ms keeps the GUI responsive at a small cost to the workers' throughput (docs/studio.md).
GIL_SWITCH_INTERVAL_S = 0.001

log = logging.getLogger(__name__)


def qt_app() -> QApplication:
    sys.setswitchinterval(GIL_SWITCH_INTERVAL_S)
    app = QApplication.instance()
    if app is None:
        app = QApplication(sys.argv[:1])
    app.setOrganizationName("Lumistage")
    app.setApplicationName("studio")
    app.setApplicationDisplayName("Lumistage studio")
    icon = resource_path("icons", "lumistage.png")
    if icon.exists():
        app.setWindowIcon(QIcon(str(icon)))
    return app  # type: ignore[return-value]


def preload_with_splash(app: QApplication) -> None:
    """The heavy imports before the window opens, with a splash screen saying what loads."""
    from PySide6.QtCore import Qt
    from PySide6.QtGui import QPixmap
    from PySide6.QtWidgets import QSplashScreen

    from app.studio.main_window import preload

    icon = resource_path("icons", "lumistage.png")
    splash = QSplashScreen(QPixmap(str(icon)) if icon.exists() else QPixmap(270, 270))
    splash.show()

    def say(text: str) -> None:
        splash.showMessage(f"Lumistage studio\n{text}", Qt.AlignmentFlag.AlignBottom
                           | Qt.AlignmentFlag.AlignHCenter, Qt.GlobalColor.white)
        app.processEvents()

    preload(say)
    # The viewport draws through the headless context on Qt's offscreen platform and wherever GL
    # renders on the CPU: open it now and let the driver compile its shaders behind the splash.
    say("opening the OpenGL context…")
    try:
        from widgets.relight_view import headless_renderer, software_gl, warm_up

        if app.platformName() == "offscreen" or software_gl():
            warm_up(headless_renderer())
    except Exception as error:  # no EGL: the viewport says so when it is shown
        log.info("no OpenGL context opened behind the splash: %s", error)
    # The preloaded libraries leave ~330,000 objects for the collector; a full collection of them
    # took 76-372 ms (on whichever thread allocated: the GUI thread too) during the preload.
    # Collected once here, behind the splash, then frozen: later full collections skip them.
    import gc

    gc.collect()
    gc.freeze()
    splash.close()


def open_window(maps: str | None = None, connect_virtual: bool = True, **kwargs):
    """The main window, shown: the technician's studio, or for ``maps`` the artist's view of that
    folder (Preview and Export; a bad folder is said in the window)."""
    from pathlib import Path

    from app.studio.main_window import MainWindow

    window = MainWindow(connect_virtual=connect_virtual and not maps,
                        maps=Path(maps) if maps else None, **kwargs)
    window.show()
    return window


def run_studio(maps: str | None = None, connect_virtual: bool = True) -> int:
    """Open the window (the artist's view of ``maps`` when given) and run the event loop."""
    from app.studio.display import require_display

    require_display()
    app = qt_app()
    preload_with_splash(app)
    window = open_window(maps, connect_virtual)  # noqa: F841 (kept alive while the loop runs)
    return app.exec()
