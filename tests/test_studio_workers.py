"""Workers: signal order, cancel, pause, errors reaching the sink, quitting, the GUI-stall bound."""

from __future__ import annotations

import sys
import threading
import time

import numpy as np
import pytest
from PySide6.QtCore import QElapsedTimer, QTimer

from app.studio.errors import ErrorSink, describe
from app.studio.workers import Worker, WorkerPool
from pipeline.errors import CancelledError, DeviceError, LumistageError


@pytest.fixture(autouse=True)
def fresh_settings(tmp_path, monkeypatch):
    monkeypatch.setenv("LUMISTAGE_SETTINGS", str(tmp_path / "settings.ini"))
    monkeypatch.setenv("LUMISTAGE_LOG_DIR", str(tmp_path / "logs"))


@pytest.fixture
def pool(qapp):
    p = WorkerPool()
    yield p
    assert p.shutdown(10_000)


def record(worker: Worker) -> list[str]:
    events: list[str] = []
    s = worker.signals
    s.started.connect(lambda: events.append("started"))
    s.yielded.connect(lambda v: events.append(f"yielded:{v}"))
    s.returned.connect(lambda v: events.append(f"returned:{v}"))
    s.errored.connect(lambda e: events.append(f"errored:{type(e).__name__}"))
    s.cancelled.connect(lambda: events.append("cancelled"))
    s.finished.connect(lambda: events.append("finished"))
    return events


def test_generator_signal_order(qtbot, pool):
    def job(_token, n):
        yield from range(n)
        return "done"

    w = Worker(job, 3)
    events = record(w)
    with qtbot.waitSignals([w.signals.started, w.signals.returned, w.signals.finished], order="strict",
                           timeout=5000):
        pool.start(w)
    qtbot.waitUntil(lambda: events[-1] == "finished")
    assert events == ["started", "yielded:0", "yielded:1", "yielded:2", "returned:done", "finished"]


def test_plain_function_and_progress_callback(qtbot, pool):
    def job(token):
        for i in range(3):
            token.progress(i, 3)
        return 42

    w = Worker(job)
    events = record(w)
    with qtbot.waitSignal(w.signals.finished, timeout=5000):
        pool.start(w)
    assert events == ["started", "yielded:(0, 3)", "yielded:(1, 3)", "yielded:(2, 3)", "returned:42",
                      "finished"]


def test_cancel_stops_at_a_yield_and_runs_cleanup(qtbot, pool):
    cleaned = threading.Event()

    def job(_token):
        try:
            i = 0
            while True:
                time.sleep(0.005)
                yield i
                i += 1
        finally:
            cleaned.set()

    w = Worker(job)
    events = record(w)
    w.signals.yielded.connect(lambda v: w.cancel() if v == 2 else None)
    with qtbot.waitSignal(w.signals.finished, timeout=5000):
        pool.start(w)
    assert events[0] == "started"
    assert events[-2:] == ["cancelled", "finished"]
    assert "returned" not in " ".join(events) and "errored" not in " ".join(events)
    assert cleaned.is_set()


def test_cancel_of_callback_style_code(qtbot, pool):
    """A pipeline function polling ``cancel()`` raises CancelledError: the worker reports cancelled."""
    def pipeline_like(cancel, progress):
        for i in range(10_000):
            if cancel():
                raise CancelledError("stopped")
            progress(i, 10_000)
            time.sleep(0.001)
        return "finished everything"

    w = Worker(lambda token: pipeline_like(token.cancelled, token.progress))
    events = record(w)
    w.signals.yielded.connect(lambda v: w.cancel() if v[0] == 5 else None)
    with qtbot.waitSignal(w.signals.finished, timeout=10_000):
        pool.start(w)
    assert events[-2:] == ["cancelled", "finished"]


def test_pause_and_resume(qtbot, pool):
    def job(_token):
        for i in range(5):
            time.sleep(0.05)  # like one photograph
            yield i

    w = Worker(job)
    events = record(w)
    w.signals.yielded.connect(lambda v: w.pause() if v == 1 else None)
    pool.start(w)
    qtbot.waitUntil(lambda: "yielded:1" in events, timeout=5000)
    qtbot.wait(100)
    seen = len(events)
    qtbot.wait(400)
    assert len(events) == seen, "a paused worker went on"
    assert events[-1] in ("yielded:1", "yielded:2")  # at most the item in flight
    assert w.token.paused
    w.resume()
    qtbot.waitUntil(lambda: events[-1] == "finished", timeout=5000)
    assert events[-2] == "returned:None"
    assert [e for e in events if e.startswith("yielded")] == [f"yielded:{i}" for i in range(5)]


def test_error_in_a_worker_reaches_the_sink(qtbot, pool):
    from app.studio.context import StudioContext
    from app.studio.session_state import StudioState
    from app.studio.settings import Settings

    sink = ErrorSink()
    ctx = StudioContext(StudioState(), pool, sink, Settings())

    def job(_token):
        yield 1
        raise DeviceError("socket://127.0.0.1:9: the LED controller does not answer")

    with qtbot.waitSignal(sink.reported, timeout=5000) as blocker:
        w = ctx.run("failing job", job, context="Capture")
    rep = blocker.args[0]
    assert rep.title == "Capture"
    assert rep.message == "socket://127.0.0.1:9: the LED controller does not answer"
    assert not rep.internal
    qtbot.waitUntil(lambda: w.done.is_set())


def test_internal_errors_are_named_and_keep_the_traceback():
    try:
        {}["missing"]
    except KeyError as exc:
        rep = describe(exc, "Reconstruction")
    assert rep.internal and rep.message == "internal error: KeyError: 'missing'"
    assert "Traceback" in rep.details
    assert describe(LumistageError("bad file: field x")).message == "bad file: field x"


def test_threading_and_sys_excepthook_reach_the_sink(qtbot, qapp):
    sink = ErrorSink()
    sink.install()
    try:
        t = threading.Thread(target=lambda: 1 / 0, name="helper")
        with qtbot.waitSignal(sink.reported, timeout=5000) as blocker:
            t.start()
            t.join()
        assert blocker.args[0].title == "Error in helper"
        assert "ZeroDivisionError" in blocker.args[0].message
        import sys

        with qtbot.waitSignal(sink.reported, timeout=5000) as blocker:
            try:
                raise LumistageError("calibration.json: version: 7 is not supported")
            except LumistageError as exc:
                sys.excepthook(type(exc), exc, exc.__traceback__)
        assert blocker.args[0].message == "calibration.json: version: 7 is not supported"
    finally:
        sink.uninstall()


def test_shutdown_cancels_and_waits(qtbot, qapp):
    pool = WorkerPool()
    stopped = threading.Event()

    def job(_token):
        try:
            while True:
                time.sleep(0.01)
                yield None
        finally:
            stopped.set()

    w = Worker(job)
    got = []
    w.signals.yielded.connect(got.append)
    pool.start(w)
    qtbot.waitUntil(lambda: len(got) > 0, timeout=5000)
    assert pool.shutdown(5000)
    assert stopped.is_set() and w.done.is_set()


def test_gui_thread_never_stalls_during_a_long_worker(qtbot, pool):
    """A heartbeat every 10 ms on the GUI thread while a worker computes for about 1.5 s."""
    clock = QElapsedTimer()
    clock.start()
    gaps: list[int] = []
    last = [0]

    def beat() -> None:
        now = clock.elapsed()
        gaps.append(now - last[0])
        last[0] = now

    heart = QTimer()
    heart.setInterval(10)
    heart.timeout.connect(beat)

    def job(_token):
        rng = np.random.default_rng(0)
        a = rng.standard_normal((300, 300)).astype(np.float32)
        t0 = time.monotonic()
        n = 0
        while time.monotonic() - t0 < 1.5:
            a = np.tanh(a @ a.T / 300.0)  # real work, in numpy (which releases the GIL)
            n += 1
            yield n
        return n

    w = Worker(job)
    got: list[int] = []
    w.signals.yielded.connect(got.append)
    heart.start()
    last[0] = clock.elapsed()
    with qtbot.waitSignal(w.signals.finished, timeout=20_000):
        pool.start(w)
    heart.stop()
    assert len(got) > 10
    assert len(gaps) > 50
    if max(gaps) >= 100:
        import os

        load = os.getloadavg()[0] / (os.cpu_count() or 1)
        if load > 2.0:  # other processes, not this one, kept the GUI thread off the CPU
            pytest.skip(f"stall {max(gaps)} ms measured on an overloaded machine (load {load:.1f} per core)")
    assert max(gaps) < 100, f"the GUI thread stalled {max(gaps)} ms"


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="per-thread niceness is Linux's")
def test_workers_run_below_the_gui_thread_s_priority_and_their_threads_inherit_it(qtbot, pool):
    import os

    from app.studio.workers import WORKER_NICE

    def niceness() -> int:
        return os.getpriority(os.PRIO_PROCESS, threading.get_native_id())

    def job(_token):
        seen = {}
        helper = threading.Thread(target=lambda: seen.setdefault("helper", niceness()))
        helper.start()
        helper.join()
        return niceness(), seen["helper"]

    w = Worker(job, name="nice")
    got = []
    w.signals.returned.connect(got.append)
    with qtbot.waitSignal(w.signals.finished, timeout=10_000):
        pool.start(w)
    gui = niceness()
    assert got == [(min(19, gui + WORKER_NICE), min(19, gui + WORKER_NICE))]
    assert niceness() == gui  # the GUI thread keeps its own


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="per-thread niceness is Linux's")
def test_a_reused_pool_thread_stays_at_the_worker_niceness(qtbot, pool):
    """Qt reuses its pool threads, and Python forgets a foreign thread's thread-locals between
    runs: a niceness raised again on every job reached 19 after four, where the studio's jobs
    got ~1.5 % of a core beside any busy process (a self-test of 20 s took over 8 minutes)."""
    import os

    from app.studio.workers import WORKER_NICE

    def seen(_token):
        tid = threading.get_native_id()
        return tid, os.getpriority(os.PRIO_PROCESS, tid)

    pool.pool.setMaxThreadCount(1)  # every job on the same thread
    got = []
    for i in range(6):
        w = Worker(seen, name=f"nice-{i}")
        w.signals.returned.connect(got.append)
        with qtbot.waitSignal(w.signals.finished, timeout=10_000):
            pool.start(w)
    gui = os.getpriority(os.PRIO_PROCESS, threading.get_native_id())
    assert len({tid for tid, _ in got}) == 1
    assert [nice for _, nice in got] == [min(19, gui + WORKER_NICE)] * 6
