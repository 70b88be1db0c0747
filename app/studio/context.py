"""What every panel gets: the studio state, the worker pool, the error sink and the settings."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from app.studio.errors import ErrorSink
from app.studio.session_state import StudioState
from app.studio.settings import Settings
from app.studio.workers import Worker, WorkerPool


@dataclass
class StudioContext:
    state: StudioState
    pool: WorkerPool
    sink: ErrorSink
    settings: Settings

    def run(self, name: str, fn: Callable[..., Any], *args: Any,
            on_yield: Callable[[Any], None] | None = None,
            on_return: Callable[[Any], None] | None = None,
            on_error: Callable[[BaseException], None] | None = None,
            on_cancel: Callable[[], None] | None = None,
            on_finish: Callable[[], None] | None = None,
            context: str = "", **kwargs: Any) -> Worker:
        """Start ``fn(token, *args)`` on a worker; its errors always reach the sink."""
        worker = Worker(fn, *args, name=name, **kwargs)
        sig = worker.signals
        if on_yield is not None:
            sig.yielded.connect(on_yield)
        if on_return is not None:
            sig.returned.connect(on_return)
        if on_cancel is not None:
            sig.cancelled.connect(on_cancel)

        def errored(exc: BaseException) -> None:
            self.sink.report(exc, context or name)
            if on_error is not None:
                on_error(exc)

        sig.errored.connect(errored)
        if on_finish is not None:
            sig.finished.connect(on_finish)
        return self.pool.start(worker)
