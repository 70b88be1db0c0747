"""``lumistage studio --self-test DIR``: the whole click-through on the virtual rig, with screenshots.

Opens the window with fresh settings (DIR/settings.ini) and sessions under DIR/sessions, then
presses the same buttons a technician would: connect to the virtual rig, calibrate the camera,
load the shipped model (mini-16; kang2018-32 with ``--rig kang2018``) and upload it, preview and
capture a small session,
reconstruct, preview and compare with the ground truth (the demo's novel lights and view),
export. After each step it saves a screenshot of the panel (DIR/NN-step.png). A heartbeat
timer measures the longest stall of the GUI thread all along.
Prints one line per step, then READY and exits 0 when every step worked; otherwise prints
what failed (a missing pipeline part is named) and exits 1.
"""

from __future__ import annotations

import contextlib
import os
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path

from PySide6.QtCore import QElapsedTimer, QEventLoop, QTimer

from app.studio.session_state import Step, StepState

# the rigs the self-test knows: the shipped model it loads, the camera binning it captures at and
# how many times longer than on mini its steps may take
SELF_TEST_RIGS = {"mini": ("mini-16", 4, 1.0), "kang2018": ("kang2018-32", 16, 5.0)}


def step_names(model: str = "mini-16") -> tuple[str, ...]:
    return ("connect to the virtual rig", "light one LED", "calibrate the camera",
            f"load the shipped model {model}",
            "upload and verify the patterns", "preview one photograph", "capture a small session",
            "reconstruct the maps",
            "compare with the ground truth", "export", "layout at 1024 x 700",
            "the viewport draws the maps")


STEP_NAMES = step_names()


# a stall at least this long also records where the other Python threads were (worst_threads)
STALL_REPORT_MS = 50
_IDLE_FILES = ("threading.py", "queue.py", "selectors.py", "thread.py")


def busy_threads_now() -> str:
    """The innermost frame of each other Python thread that is not waiting (threading, queue,
    selectors): right after a long stall, close to what competed with the GUI thread."""
    import threading
    import traceback

    names = {t.ident: t.name for t in threading.enumerate()}
    me = threading.get_ident()
    found = []
    for ident, frame in sys._current_frames().items():
        if ident == me:
            continue
        top = traceback.extract_stack(frame)[-1]
        if Path(top.filename).name in _IDLE_FILES:
            continue
        found.append(f"{names.get(ident, ident)} in {Path(top.filename).name}:{top.lineno} {top.name}")
    return "; ".join(found) or "none busy"


class Heartbeat:
    """A 10 ms timer on the GUI thread; the longest gap between ticks is the longest stall.

    It also keeps the GUI thread's own CPU time between ticks (``busy_ms``): a long gap with
    little CPU means the thread waited (other processes, the GIL), not that it worked.
    ``activity`` names what the click-through is doing, so the longest stall says where it was;
    the click-through's own measuring (grabbing screenshots, font metrics) runs ``paused``:
    a technician's window never does that work.
    """

    def __init__(self, interval_ms: int = 10) -> None:
        self.clock = QElapsedTimer()
        self.timer = QTimer()
        self.timer.setInterval(interval_ms)
        self.timer.timeout.connect(self._tick)
        self.last = 0
        self.last_cpu = 0.0
        self.worst_ms = 0
        self.worst_busy_ms = 0
        self.interval = interval_ms
        self.activity = "starting"
        self.worst_where = ""
        self.worst_threads = ""

    def start(self) -> None:
        self.clock.start()
        self.last = 0
        self.last_cpu = time.thread_time()
        self.worst_ms = 0
        self.worst_busy_ms = 0
        self.worst_where = ""
        self.worst_threads = ""
        self.timer.start()

    def _tick(self) -> None:
        now = self.clock.elapsed()
        cpu = time.thread_time()
        stall = now - self.last - self.interval
        if stall > self.worst_ms:
            self.worst_ms, self.worst_where = stall, self.activity
            self.worst_threads = busy_threads_now() if stall >= STALL_REPORT_MS else ""
        self.worst_busy_ms = max(self.worst_busy_ms, round((cpu - self.last_cpu) * 1000))
        self.last, self.last_cpu = now, cpu

    @contextlib.contextmanager
    def doing(self, activity: str) -> Iterator[None]:
        before, self.activity = self.activity, activity
        try:
            yield
        finally:
            self.activity = before

    @contextlib.contextmanager
    def paused(self) -> Iterator[None]:
        """The gap while the body runs is not a stall of the studio (the harness's own work)."""
        try:
            yield
        finally:
            self.last, self.last_cpu = self.clock.elapsed(), time.thread_time()

    def stop(self) -> int:
        self.timer.stop()
        return self.worst_ms


def pump(ms: int) -> None:
    loop = QEventLoop()
    QTimer.singleShot(ms, loop.quit)
    loop.exec()


def wait_for(predicate: Callable[[], bool], timeout_s: float) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return True
        pump(50)
    return predicate()


class ClickThrough:
    def __init__(self, window, out: Path, heart: Heartbeat, patience: float = 1.0) -> None:
        self.patience = patience  # x every step's time limit (the 10,240-LED rig is slower)
        self.heart = heart
        self.w = window
        self.out = out
        self.results: list[tuple[str, bool, str]] = []
        self.shot = 0

    def screenshot(self, step: Step, suffix: str = "") -> Path:
        with self.heart.doing(f"showing the {step.value} step{suffix}"):
            self.w.show_step(step)
            pump(300)
        self.shot += 1
        path = self.out / f"{self.shot:02d}-{step.value.lower()}{suffix}.png"
        with self.heart.paused():
            self.w.grab().save(str(path))
        return path

    def click(self, button) -> Callable[[], None]:
        def press() -> None:
            if not button.isEnabled():
                raise RuntimeError(f"the {button.text()!r} button is disabled")
            button.click()
        return press

    def check_layout(self, width: int = 1024, height: int = 700) -> bool:
        """Every step at a laptop's size: no text cut off (Qt's font metrics), the window not forced
        larger (app/studio/layout_check.py); screenshots of two steps at that size."""
        from PySide6.QtCore import QSize

        from app.studio.layout_check import text_problems, window_problems
        from app.studio.session_state import STEPS

        size = QSize(width, height)
        before = self.w.size()
        self.heart.activity = f"resizing the window to {width} x {height}, every step shown"
        self.w.resize(size)
        problems: list[str] = []
        for step in STEPS:
            self.w.show_step(step)
            pump(100)
            with self.heart.paused():
                problems += window_problems(self.w, size) + text_problems(self.w, step.value)
                if step in (Step.CAPTURE, Step.PREVIEW):
                    self.shot += 1
                    name = f"{self.shot:02d}-{step.value.lower()}-{width}x{height}.png"
                    self.w.grab().save(str(self.out / name))
        self.w.resize(before)
        self.heart.activity = "the click-through"
        name = f"layout at {width} x {height}"
        problems = list(dict.fromkeys(problems))  # the same window problem in every step once
        ok = not problems
        why = "every text fits" if ok else f"{len(problems)} cut off: " + "; ".join(problems[:8])
        self.results.append((name, ok, why))
        print(f"{'ok  ' if ok else 'FAIL'} {name}: {why}", flush=True)
        return ok

    def check_viewport(self, pre) -> bool:
        """The relight viewport shows the maps (not a blank widget) under the light, an environment,
        on a sphere and on cloth; a screenshot of each."""
        import numpy as np

        name = "the viewport draws the maps"
        view = pre.relight
        if view is None:
            self.results.append((name, False, "no viewport in this build"))
            print(f"FAIL {name}: no viewport in this build", flush=True)
            return False
        spreads = []
        for what, env, surface in (("-environment", 2, 0), ("-sphere", 1, 1), ("-cloth", 1, 2)):
            with self.heart.doing(f"choosing the preview's {what[1:]}"):
                pre.env_combo.setCurrentIndex(env)
                pre.surface.setCurrentIndex(surface)
            self.screenshot(Step.PREVIEW, what)
            with self.heart.paused():
                img = view.grab_image().convertToFormat(view.grab_image().Format.Format_RGB888)
                arr = np.frombuffer(img.constBits(), np.uint8).reshape(img.height(), img.bytesPerLine())
                spreads.append(float(arr[:, :img.width() * 3].std()))
        with self.heart.doing("choosing the preview's point light on the flat sample"):
            pre.env_combo.setCurrentIndex(0)
            pre.surface.setCurrentIndex(0)
        ok = min(spreads) > 5.0  # a blank viewport is one colour
        why = (f"{type(view).__name__}: picture spread {', '.join(f'{s:.0f}' for s in spreads)} "
               "(environment, sphere, cloth)")
        self.results.append((name, ok, why))
        print(f"{'ok  ' if ok else 'FAIL'} {name}: {why}", flush=True)
        return ok

    def step(self, step: Step, name: str, action: Callable[[], None], timeout_s: float,
             done: Callable[[], bool] | None = None) -> bool:
        """Press a button, wait for the step to be done (or to need attention), report."""
        self.w.show_step(step)
        pump(200)  # the panel switch and the last screenshot are not part of this step
        errors_before = len(self.w.sink.history)
        t0 = time.monotonic()
        stall0, busy0 = self.heart.worst_ms, self.heart.worst_busy_ms
        where0, threads0 = self.heart.worst_where, self.heart.worst_threads
        self.heart.worst_ms = self.heart.worst_busy_ms = 0
        self.heart.activity = name
        try:
            action()
        except RuntimeError as exc:
            self.results.append((name, False, str(exc)))
            print(f"FAIL {name}: {exc}", flush=True)
            return False
        finished = done or (lambda: self.w.state.step_state(step) in (StepState.DONE, StepState.ATTENTION)
                            and not self.w.pool.busy())
        timeout_s *= self.patience
        ok_wait = wait_for(lambda: finished() and not self.w.pool.busy(), timeout_s)
        self.heart.activity = "the click-through"
        errors = self.w.sink.history[errors_before:]
        state, note = self.w.state.steps[step]
        ok = ok_wait and not errors
        why = note
        if errors:
            why = errors[-1].message
        elif not ok_wait:
            why = f"did not finish within {timeout_s:.0f} s ({state.value}: {note})"
        stall, busy = self.heart.worst_ms, self.heart.worst_busy_ms
        if stall0 > stall:
            self.heart.worst_ms, self.heart.worst_where, self.heart.worst_threads = stall0, where0, threads0
        self.heart.worst_busy_ms = max(busy0, busy)
        took = (f"[{time.monotonic() - t0:.1f} s; GUI thread: longest stall {stall} ms, "
                f"longest busy {busy} ms]")
        self.results.append((name, ok, f"{why} {took}"))
        print(f"{'ok  ' if ok else 'FAIL'} {name}: {why} {took}", flush=True)
        return ok


def run_self_test(out_dir: str, binning: int | None = None, all_renders: bool = True,
                  rig: str = "mini") -> int:
    """``rig``: a key of SELF_TEST_RIGS (its shipped model is loaded); ``binning`` of the virtual
    camera (default the rig's: 4 on mini, 64 x 51 pixels; 16 on kang2018, 171 x 137);
    ``all_renders`` compares under all of the demo's lights (else the first only, faster)."""
    if rig not in SELF_TEST_RIGS:
        raise ValueError(f"the self-test runs on {' or '.join(SELF_TEST_RIGS)}, not {rig!r}")
    model, default_binning, patience = SELF_TEST_RIGS[rig]
    binning = default_binning if binning is None else binning
    out = Path(out_dir).resolve()
    out.mkdir(parents=True, exist_ok=True)
    os.environ["LUMISTAGE_SETTINGS"] = str(out / "settings.ini")
    os.environ.setdefault("LUMISTAGE_LOG_DIR", str(out / "logs"))
    (out / "settings.ini").unlink(missing_ok=True)
    import shutil

    shutil.rmtree(out / "sessions", ignore_errors=True)

    from app.studio.display import offscreen_when_headless

    offscreen_when_headless()  # a self-test needs no screen (Qt's offscreen platform, GL by EGL)
    from app.studio.application import qt_app
    from app.studio.main_window import MainWindow
    from app.studio.settings import Settings

    app = qt_app()
    from app.studio.application import preload_with_splash

    preload_with_splash(app)  # as `lumistage studio` does: before the window and its heartbeat
    settings = Settings()
    settings.set("sessions_root", str(out / "sessions"))
    settings.set("rig", rig)
    settings.set("device_url", "virtual")
    window = MainWindow(settings=settings, connect_virtual=True)
    window.resize(1280, 960)
    window.show()
    heart = Heartbeat()
    heart.start()
    ct = ClickThrough(window, out, heart, patience)
    p = window.panels
    st = window.state
    try:
        ct.step(Step.RIG, "connect to the virtual rig", lambda: None, 30,
                lambda: st.step_state(Step.RIG) == StepState.DONE)
        rig = p[Step.RIG]
        rig.led_spin.setValue(300)
        ct.step(Step.RIG, "light one LED", ct.click(rig.led_button), 30,
                lambda: st.virtual is not None and st.virtual.controller.led_state()[300] > 0
                and rig.layout_view.values is not None and rig.layout_view.values[300] > 0)
        ct.screenshot(Step.RIG)
        ct.step(Step.CALIBRATE, "calibrate the camera", lambda: p[Step.CALIBRATE].run_calibration("camera"),
                120,
                lambda: st.calibration_path is not None)
        ct.screenshot(Step.CALIBRATE)
        if ct.step(Step.PATTERNS, f"load the shipped model {model}", lambda: p[Step.PATTERNS].load(model),
                   120, lambda: st.model is not None):
            ct.step(Step.PATTERNS, "upload and verify the patterns",
                    ct.click(p[Step.PATTERNS].upload_button), 60)
        ct.screenshot(Step.PATTERNS)
        cap = p[Step.CAPTURE]
        cap.set_session_folder(out / "sessions" / "self-test")
        cap.binning.setValue(binning)
        if st.model is not None:
            ct.step(Step.CAPTURE, "preview one photograph", ct.click(cap.preview_button), 120,
                    lambda: cap.preview.image is not None)
            ct.step(Step.CAPTURE, "capture a small session", ct.click(cap.start_button), 300)
        ct.screenshot(Step.CAPTURE)
        rec = p[Step.RECONSTRUCT]
        if st.session_folder is not None and st.step_state(Step.CAPTURE) == StepState.DONE:
            ct.step(Step.RECONSTRUCT, "reconstruct the maps", ct.click(rec.start_button), 600)
        ct.screenshot(Step.RECONSTRUCT)
        pre = p[Step.PREVIEW]
        if st.maps_folder is not None:
            pump(500)
            ct.screenshot(Step.PREVIEW, "-relight")
            ct.check_viewport(pre)
            pre.tabs.setCurrentIndex(1)
            ct.screenshot(Step.PREVIEW, "-maps")
            pre.tabs.setCurrentIndex(2)
            if pre.truth is not None:
                if all_renders:
                    pre.light_combo.setCurrentIndex(pre.light_combo.count() - 1)  # all, as the demo
                if ct.step(Step.PREVIEW, "compare with the ground truth", ct.click(pre.compare_button), 240,
                           lambda: getattr(pre, "last_metrics", None) is not None):
                    print(f"     {pre.compare_label.text()}", flush=True)
            ct.screenshot(Step.PREVIEW, "-compare")
            pre.tabs.setCurrentIndex(0)
        else:
            ct.screenshot(Step.PREVIEW)
        exp = p[Step.EXPORT]
        if st.maps_folder is not None and exp.format_combo.count():
            ct.step(Step.EXPORT, "export", ct.click(exp.export_button), 120)
        ct.screenshot(Step.EXPORT)
        ct.check_layout()
    finally:
        worst = heart.stop()
        worst_busy = heart.worst_busy_ms
        window.close()
        app.processEvents()
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    print(f"GUI thread (heartbeat every {heart.interval} ms): longest stall {worst} ms "
          f"({heart.worst_where}), longest busy stretch {worst_busy} ms of its own CPU; "
          f"machine load {load:.1f} on {os.cpu_count()} cores")
    if heart.worst_threads:
        print(f"  right after it, the other threads: {heart.worst_threads}")
    missing = [name for name, ok, _ in ct.results if not ok]
    expected = set(step_names(model))
    skipped = sorted(expected - {name for name, _, _ in ct.results})
    for name in skipped:
        print(f"SKIP {name}: an earlier step did not finish", flush=True)
    print(f"screenshots in {out}: {', '.join(sorted(p.name for p in out.glob('*.png')))}")
    if missing or skipped:
        print(f"NOT READY: {len(missing)} step(s) failed, {len(skipped)} skipped", flush=True)
        return 1
    print("READY", flush=True)
    sys.stdout.flush()
    return 0
