"""The one error sink: every exception the studio sees ends here as one readable message.

``sys.excepthook``, ``threading.excepthook`` and worker errors all call ``ErrorSink.report``.
A ``LumistageError`` is the user's problem (a bad file, a missing device) and shows its own
line; anything else is an internal error, shown with its type and kept with the traceback
in the log. The sink is thread-safe: reports from other threads are queued to the GUI thread.
"""

from __future__ import annotations

import logging
import sys
import threading
import traceback
from dataclasses import dataclass
from types import TracebackType

from PySide6.QtCore import QObject, Qt, Signal, Slot

from pipeline.errors import CancelledError, LumistageError

log = logging.getLogger("lumistage.studio")


@dataclass(frozen=True)
class ErrorReport:
    """What the user sees: a short title, one readable line, and the details for the log."""

    title: str
    message: str
    details: str = ""
    internal: bool = False
    source: str = ""  # the job that failed: its next success resolves the report


def describe(exc: BaseException, context: str = "", source: str = "") -> ErrorReport:
    """Turn an exception into the message a technician can act on."""
    title = context or "Error"
    details = "".join(traceback.format_exception(type(exc), exc, exc.__traceback__))
    if isinstance(exc, CancelledError):
        return ErrorReport(title, f"cancelled: {exc}" if str(exc) else "cancelled", details, source=source)
    if isinstance(exc, LumistageError | OSError):
        return ErrorReport(title, str(exc), details, source=source)
    text = str(exc) or "(no message)"
    return ErrorReport(title, f"internal error: {type(exc).__name__}: {text}", details, internal=True,
                       source=source)


class ErrorSink(QObject):
    """Collects every error; the main window shows ``reported`` in its error bar and the log."""

    reported = Signal(object)  # ErrorReport, always delivered on the GUI thread
    resolved = Signal(str)  # a job succeeded: its earlier report no longer holds
    _incoming = Signal(object)
    _resolving = Signal(str)

    def __init__(self, parent: QObject | None = None) -> None:
        super().__init__(parent)
        self.history: list[ErrorReport] = []
        # Both queued, so a success is delivered after any report of the same job sent before it.
        self._incoming.connect(self._deliver, Qt.ConnectionType.QueuedConnection)
        self._resolving.connect(self.resolved, Qt.ConnectionType.QueuedConnection)
        self._old_excepthook = None
        self._old_threading_hook = None

    def report(self, exc: BaseException, context: str = "", source: str = "") -> ErrorReport:
        """Report an exception from any thread; ``source`` names the job, for ``resolve``."""
        rep = describe(exc, context, source)
        self.report_message(rep)
        return rep

    def resolve(self, source: str) -> None:
        """The job ``source`` worked this time: a shown report of it is out of date."""
        self._resolving.emit(source)

    def report_message(self, rep: ErrorReport) -> None:
        if rep.internal:
            log.error("%s: %s\n%s", rep.title, rep.message, rep.details)
        else:
            log.warning("%s: %s", rep.title, rep.message)
        self._incoming.emit(rep)

    @Slot(object)
    def _deliver(self, rep: ErrorReport) -> None:
        self.history.append(rep)
        self.reported.emit(rep)

    # -- hooks -------------------------------------------------------------------------
    def install(self) -> None:
        """Route uncaught exceptions of the GUI thread and of Python threads here."""
        self._old_excepthook = sys.excepthook
        self._old_threading_hook = threading.excepthook
        sys.excepthook = self._excepthook
        threading.excepthook = self._threading_hook

    def uninstall(self) -> None:
        if self._old_excepthook is not None:
            sys.excepthook = self._old_excepthook
            threading.excepthook = self._old_threading_hook  # type: ignore[assignment]
            self._old_excepthook = self._old_threading_hook = None

    def _excepthook(self, kind: type[BaseException], exc: BaseException,
                    tb: TracebackType | None) -> None:
        if issubclass(kind, KeyboardInterrupt):
            assert self._old_excepthook is not None
            self._old_excepthook(kind, exc, tb)
            return
        self.report(exc.with_traceback(tb), "Unexpected error")

    def _threading_hook(self, args: threading.ExceptHookArgs) -> None:
        if args.exc_value is not None:
            name = args.thread.name if args.thread is not None else "a thread"
            self.report(args.exc_value, f"Error in {name}")
