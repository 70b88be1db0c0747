"""The log panel, and where the studio's log goes: the panel and a rotating file.

A logging.Handler emits each record through a Qt signal, so records from worker threads are
appended on the GUI thread. The file is ``<user data>/logs/studio.log`` (QStandardPaths),
or ``LUMISTAGE_LOG_DIR`` when set; the last 3 files of 1 MB are kept.
"""

from __future__ import annotations

import logging
import logging.handlers
import os
from pathlib import Path

from PySide6.QtCore import QObject, QStandardPaths, Signal
from PySide6.QtGui import QColor, QTextCharFormat, QTextCursor
from PySide6.QtWidgets import QHBoxLayout, QPlainTextEdit, QPushButton, QVBoxLayout, QWidget

FORMAT = "%(asctime)s %(levelname)-7s %(name)s: %(message)s"


def log_dir() -> Path:
    env = os.environ.get("LUMISTAGE_LOG_DIR")
    if env:
        return Path(env)
    base = QStandardPaths.writableLocation(QStandardPaths.StandardLocation.AppDataLocation)
    return Path(base or Path.home() / ".lumistage") / "logs"


def file_handler() -> logging.Handler:
    folder = log_dir()
    folder.mkdir(parents=True, exist_ok=True)
    handler = logging.handlers.RotatingFileHandler(folder / "studio.log", maxBytes=1_000_000,
                                                   backupCount=3, encoding="utf-8")
    handler.setFormatter(logging.Formatter(FORMAT))
    return handler


class _Bridge(QObject):
    record = Signal(str, int)


class QtLogHandler(logging.Handler):
    """Formats records and hands them to the GUI thread."""

    def __init__(self) -> None:
        super().__init__(logging.INFO)
        self.bridge = _Bridge()
        self.setFormatter(logging.Formatter("%(asctime)s %(levelname)s: %(message)s", "%H:%M:%S"))

    def emit(self, record: logging.LogRecord) -> None:
        try:
            msg = self.format(record)
            if record.exc_info:
                msg = msg.split("\n", 1)[0]
            self.bridge.record.emit(msg, record.levelno)
        except RuntimeError:  # the panel is gone (quitting): nothing to show it in
            pass


class LogPanel(QWidget):
    """Read-only log with colours by level, Clear and a path to the log file."""

    MAX_LINES = 5000

    def __init__(self, parent: QWidget | None = None) -> None:
        super().__init__(parent)
        self.text = QPlainTextEdit()
        self.text.setReadOnly(True)
        self.text.setMaximumBlockCount(self.MAX_LINES)
        self.text.setToolTip("What the studio did and every error it met (also written to the log file)")
        clear = QPushButton("Clear")
        clear.clicked.connect(self.text.clear)
        row = QHBoxLayout()
        row.addStretch(1)
        row.addWidget(clear)
        layout = QVBoxLayout(self)
        layout.setContentsMargins(2, 2, 2, 2)
        layout.addWidget(self.text, 1)
        layout.addLayout(row)
        self.handler = QtLogHandler()
        self.handler.bridge.record.connect(self.append)

    def append(self, message: str, level: int = logging.INFO) -> None:
        fmt = QTextCharFormat()
        if level >= logging.ERROR:
            fmt.setForeground(QColor(220, 50, 50))
        elif level >= logging.WARNING:
            fmt.setForeground(QColor(200, 130, 0))
        cursor = self.text.textCursor()
        cursor.movePosition(QTextCursor.MoveOperation.End)
        cursor.insertText(message + "\n", fmt)
        self.text.setTextCursor(cursor)
        self.text.ensureCursorVisible()

    def lines(self) -> list[str]:
        return self.text.toPlainText().splitlines()
