"""What every panel gets: the studio state, the worker pool, the error sink and the settings."""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from app.studio.errors import ErrorSink
from app.studio.session_state import StudioState
from app.studio.settings import Settings
from app.studio.workers import Worker, WorkerPool

log = logging.getLogger("lumistage.studio")


@dataclass
class StudioContext:
    state: StudioState
    pool: WorkerPool
    sink: ErrorSink
    settings: Settings
    closed: bool = False  # the window has closed: what its workers report afterwards is dropped

    def _guard(self, fn: Callable[..., None]) -> Callable[..., None]:
        """``fn`` unless the window has closed: a worker's report queued before the window went
        would otherwise reach widgets that no longer exist."""
        def call(*args: Any) -> None:
            if not self.closed:
                fn(*args)
        return call

    def run(self, name: str, fn: Callable[..., Any], *args: Any,
            on_yield: Callable[[Any], None] | None = None,
            on_return: Callable[[Any], None] | None = None,
            on_error: Callable[[BaseException], None] | None = None,
            on_cancel: Callable[[], None] | None = None,
            on_finish: Callable[[], None] | None = None,
            context: str = "", report: bool = True, **kwargs: Any) -> Worker:
        """Start ``fn(token, *args)`` on a worker. Its errors reach the sink (only the log when
        ``report`` is False: work the studio started by itself, such as reloading the last model);
        its success resolves an earlier error of the same job."""
        worker = Worker(fn, *args, name=name, **kwargs)
        sig = worker.signals
        guard = self._guard
        if on_yield is not None:
            sig.yielded.connect(guard(on_yield))
        sig.returned.connect(guard(lambda _r: self.sink.resolve(name)))
        if on_return is not None:
            sig.returned.connect(guard(on_return))
        if on_cancel is not None:
            sig.cancelled.connect(guard(on_cancel))

        def errored(exc: BaseException) -> None:
            if report:
                self.sink.report(exc, context or name, source=name)
            else:
                log.warning("%s: %s", context or name, exc)
            if on_error is not None:
                on_error(exc)

        sig.errored.connect(guard(errored))
        if on_finish is not None:
            sig.finished.connect(guard(on_finish))
        return self.pool.start(worker)
