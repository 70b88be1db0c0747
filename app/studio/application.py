"""Starting the studio: the QApplication, its names (for QSettings) and the main window."""

from __future__ import annotations

import sys

from PySide6.QtWidgets import QApplication


def qt_app() -> QApplication:
    app = QApplication.instance()
    if app is None:
        app = QApplication(sys.argv[:1])
    app.setOrganizationName("Lumistage")
    app.setApplicationName("studio")
    app.setApplicationDisplayName("Lumistage studio")
    return app  # type: ignore[return-value]


def run_studio(maps: str | None = None, connect_virtual: bool = True) -> int:
    """Open the window (straight into Preview when ``maps`` is given) and run the event loop."""
    from pathlib import Path

    from app.studio.main_window import MainWindow

    app = qt_app()
    window = MainWindow(connect_virtual=connect_virtual)
    window.show()
    if maps:
        window.open_maps(Path(maps))
    return app.exec()
