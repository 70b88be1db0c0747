"""Workers that run pipeline jobs off the GUI thread (superqt-style generator workers).

A job is a function ``fn(token, *args)``. If it returns a generator, each ``yield`` is a
progress report (emitted as ``yielded``) and the point where a cancel or a pause is
honoured. Callback-style pipeline functions take ``token.progress`` and ``token.cancelled``
as their ``progress``/``cancel`` arguments instead. Signals, in order::

    started, yielded*, (returned | errored | cancelled), finished

A QRunnable cannot carry signals, so each worker has a separate ``WorkerSignals`` QObject
that lives on the GUI thread; emissions from the worker thread are queued. Workers never
touch widgets. The ``WorkerPool`` is owned by the main window, which cancels and waits for
every worker on quit.
"""

from __future__ import annotations

import inspect
import logging
import os
import sys
import threading
from collections.abc import Callable
from typing import Any

from PySide6.QtCore import QObject, QRunnable, QThreadPool, Signal

from pipeline.errors import CancelledError

log = logging.getLogger("lumistage.studio.workers")

# Linux schedules each thread by its own niceness: pool threads at +5 leave a core to the GUI
# thread (nice 0) whenever both want one (the self-test's stalls with little GUI-thread CPU were
# the GUI thread runnable with both cores busy, docs/studio.md). Threads a job starts (the
# fitter's pool, torch's OpenMP team of that thread) inherit it.
WORKER_NICE = 5
MAX_NICE = 19


def lower_this_threads_priority(step: int = WORKER_NICE) -> None:
    """Run the calling thread ``step`` nicer than the process's main thread (Linux only:
    elsewhere the process's priority is shared by its threads, and it is left alone).

    The target is absolute, so calling it again on a reused thread changes nothing: Qt reuses
    its pool threads and Python forgets a foreign thread's thread-locals between runs, so a
    relative step taken "once per thread" was taken on every job (docs/studio.md)."""
    if not sys.platform.startswith("linux"):
        return
    tid = threading.get_native_id()
    try:
        # PRIO_PROCESS with the process id reads the main thread's niceness on Linux
        target = min(MAX_NICE, os.getpriority(os.PRIO_PROCESS, os.getpid()) + step)
        if os.getpriority(os.PRIO_PROCESS, tid) < target:  # never back up: that needs a right
            os.setpriority(os.PRIO_PROCESS, tid, target)
    except OSError as exc:  # e.g. a sandbox without the right: the job still runs
        log.debug("worker thread priority unchanged: %s", exc)


class CancelToken:
    """Shared between the GUI and a worker: cancel, pause/resume, and a progress callback."""

    def __init__(self) -> None:
        self._cancel = threading.Event()
        self._running = threading.Event()
        self._running.set()
        self._progress: Callable[[Any], None] | None = None

    def cancel(self) -> None:
        self._cancel.set()
        self._running.set()  # a paused worker must wake up to notice the cancel

    def cancelled(self) -> bool:
        return self._cancel.is_set()

    def pause(self) -> None:
        self._running.clear()

    def resume(self) -> None:
        self._running.set()

    @property
    def paused(self) -> bool:
        return not self._running.is_set()

    def checkpoint(self) -> None:
        """Block while paused; raise CancelledError once cancelled (for callback-style code)."""
        self._running.wait()
        if self._cancel.is_set():
            raise CancelledError("cancelled by the user")

    def progress(self, *values: Any) -> None:
        """A progress callback for pipeline functions: ``progress(done, total)`` and the like."""
        if self._progress is not None:
            self._progress(values if len(values) != 1 else values[0])


class WorkerSignals(QObject):
    started = Signal()
    yielded = Signal(object)
    returned = Signal(object)
    errored = Signal(object)  # the exception
    cancelled = Signal()
    finished = Signal()


class Worker(QRunnable):
    """Runs ``fn(token, *args, **kwargs)`` on a pool thread and reports through ``signals``."""

    def __init__(self, fn: Callable[..., Any], *args: Any, name: str = "", **kwargs: Any) -> None:
        super().__init__()
        self.setAutoDelete(False)  # the pool keeps the Python object alive until finished
        self.fn = fn
        self.args = args
        self.kwargs = kwargs
        self.name = name or getattr(fn, "__name__", "job")
        self.token = CancelToken()
        self.token._progress = self._emit_progress
        self.signals = WorkerSignals()
        self.done = threading.Event()

    def _emit_progress(self, value: Any) -> None:
        self.signals.yielded.emit(value)

    def cancel(self) -> None:
        self.token.cancel()

    def pause(self) -> None:
        self.token.pause()

    def resume(self) -> None:
        self.token.resume()

    def run(self) -> None:  # runs on the pool thread
        lower_this_threads_priority()
        sig = self.signals
        sig.started.emit()
        try:
            result = self.fn(self.token, *self.args, **self.kwargs)
            if inspect.isgenerator(result):
                result = self._drive(result)
            if self.token.cancelled():
                raise CancelledError("cancelled by the user")
        except CancelledError:
            log.info("%s cancelled", self.name)
            sig.cancelled.emit()
        except BaseException as exc:  # every error goes to the sink through `errored`
            sig.errored.emit(exc)
        else:
            sig.returned.emit(result)
        finally:
            self.done.set()
            sig.finished.emit()

    def _drive(self, gen: Any) -> Any:
        try:
            while True:
                self.token.checkpoint()
                try:
                    value = next(gen)
                except StopIteration as stop:
                    return stop.value
                self.signals.yielded.emit(value)
        finally:
            gen.close()  # GeneratorExit at the yield: the pipeline's own cleanup runs


class WorkerPool(QObject):
    """Starts workers on a private thread pool and keeps them until they finish."""

    active_changed = Signal(int)

    def __init__(self, parent: QObject | None = None, max_threads: int = 4) -> None:
        super().__init__(parent)
        self.pool = QThreadPool(self)
        self.pool.setMaxThreadCount(max_threads)
        self.active: list[Worker] = []
        self.closed = False  # shut down: finished reports still queued are dropped

    def start(self, worker: Worker) -> Worker:
        self.active.append(worker)
        worker.signals.finished.connect(lambda w=worker: self._forget(w))
        self.pool.start(worker)
        self.active_changed.emit(len(self.active))
        return worker

    def _forget(self, worker: Worker) -> None:
        if self.closed:
            return
        if worker in self.active:
            self.active.remove(worker)
            self.active_changed.emit(len(self.active))

    def busy(self, name: str | None = None) -> bool:
        return any(name is None or w.name == name for w in self.active if not w.done.is_set())

    def cancel_all(self) -> None:
        for w in list(self.active):
            w.cancel()

    def shutdown(self, timeout_ms: int = 30000) -> bool:
        """Cancel every worker and wait for them (called on quit); True when all stopped."""
        self.cancel_all()
        ok = self.pool.waitForDone(timeout_ms)
        self.closed = True
        self.active = [w for w in self.active if not w.done.is_set()]
        if not ok:
            log.error("workers still running after %d ms: %s", timeout_ms,
                      ", ".join(w.name for w in self.active))
        return ok
