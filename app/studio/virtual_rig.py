"""The studio's virtual rig: its LED controller runs in a process of its own.

``lumistage virtual-rig serve --pty --until-stdin-closes`` is started with the connection and
stopped with it. The studio then talks to the virtual rig exactly as to a real one: over a
serial line to another process, whose Python runs on its own interpreter (the device side of
the protocol does not take the studio's GIL), and which can stop answering on its own. The
virtual camera cannot read that device's LEDs; it follows what the studio told the device to
show (``TrackedController``, the ``controller`` of the handle).

No orphans: the child stops when its standard input closes, which happens when ``stop()``
closes the pipe and also when the studio exits or is killed (the OS closes the pipe).
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import re
import select
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import IO, Any

from pipeline.errors import DeviceError

log = logging.getLogger("lumistage.studio.virtual_rig")

READY_TIMEOUT_S = 30.0  # a cold start under load imports numpy and the rig code first
STOP_TIMEOUT_S = 5.0
CHILD_NICENESS = 10
URL_LINE = re.compile(r"connect with: --device (\S+)")


def serve_command() -> list[str]:
    """How to run ``lumistage`` from this process: the bundle itself when frozen."""
    if getattr(sys, "frozen", False):
        return [sys.executable]
    return [sys.executable, "-m", "app.cli.main"]


def _rig_argument(rig: Any, folder: Path) -> str:
    """``--rig`` for the child: the rig's file, or its document written to ``folder``."""
    if rig.path and Path(rig.path).is_file():
        return str(rig.path)
    path = folder / "rig.json"
    path.write_text(json.dumps(rig.source), encoding="utf-8")
    return str(path)


class ControllerProcess:
    """A virtual LED controller in a child process: ``url`` to open, ``stop()`` to end it."""

    def __init__(self, proc: subprocess.Popen, url: str) -> None:
        self.proc = proc
        self.url = url
        self.controller: Any = None  # what the host told it to show (set by open_virtual_rig)

    @property
    def pid(self) -> int:
        return self.proc.pid

    @property
    def running(self) -> bool:
        return self.proc.poll() is None

    def _close_stdin(self) -> None:
        stdin = self.proc.stdin
        if stdin is not None and not stdin.closed:
            with contextlib.suppress(OSError):
                stdin.close()

    def stop_soon(self) -> None:
        """``stop()`` without waiting here: for the GUI thread (the child needs tens of ms to exit,
        more on a loaded machine); a daemon thread reaps it, terminating or killing if it lingers."""
        self._close_stdin()
        threading.Thread(target=self.stop, daemon=True, name=f"controller-{self.pid}-stop").start()

    def stop(self) -> None:
        """Close the child's stdin (it stops by itself), then terminate or kill if it lingers."""
        proc = self.proc
        self._close_stdin()
        try:
            proc.wait(STOP_TIMEOUT_S)
        except subprocess.TimeoutExpired:
            proc.terminate()
            try:
                proc.wait(STOP_TIMEOUT_S)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
        if proc.returncode not in (0, None):
            log.warning("the virtual rig's controller process %d exited with %s", proc.pid, proc.returncode)

    def __enter__(self) -> ControllerProcess:
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()


def _drain(stream: IO[bytes], pid: int, level: int) -> None:
    """The child's later output into the studio's log (a full pipe would block the child)."""
    with contextlib.suppress(OSError, ValueError):  # closed under us when the studio exits
        for raw in stream:
            line = raw.decode("utf-8", "replace").rstrip()
            if line:
                log.log(level, "controller process %d: %s", pid, line)


def _wait_for_url(proc: subprocess.Popen, deadline: float) -> str:
    """Read the child's announcement up to the URL line; a child that dies or says nothing fails."""
    assert proc.stdout is not None
    seen: list[str] = []
    fd = proc.stdout.fileno()
    buffer = b""
    while time.monotonic() < deadline:
        readable, _, _ = select.select([fd], [], [], 0.1)
        if not readable:
            if proc.poll() is not None:
                break
            continue
        chunk = os.read(fd, 4096)
        if not chunk:
            break
        buffer += chunk
        *lines, buffer = buffer.split(b"\n")
        for raw in lines:
            line = raw.decode("utf-8", "replace")
            seen.append(line)
            match = URL_LINE.search(line)
            if match:
                return match.group(1)
    proc.kill()
    proc.wait()
    err = proc.stderr.read().decode("utf-8", "replace") if proc.stderr is not None else ""
    said = err or "\n".join(seen)
    why = said.strip().splitlines()[-1] if said.strip() else (
        f"exit status {proc.returncode}" if time.monotonic() < deadline
        else f"no answer within {READY_TIMEOUT_S:g} s")
    raise DeviceError(f"the virtual rig's LED controller process did not start: {why}")


def start_controller_process(rig: Any, slots: int = 64,
                             ready_timeout_s: float = READY_TIMEOUT_S) -> ControllerProcess:
    """Start ``lumistage virtual-rig serve`` for ``rig`` and wait for the line it serves on."""
    pty = os.name == "posix"  # elsewhere the child serves on a free loopback TCP port
    with tempfile.TemporaryDirectory(prefix="lumistage-rig-") as tmp:
        cmd = [*serve_command(), "virtual-rig", "serve", "--rig", _rig_argument(rig, Path(tmp)),
               "--slots", str(slots), "--until-stdin-closes", *(["--pty"] if pty else ["--port", "0"])]
        env = {**os.environ, "PYTHONUNBUFFERED": "1"}
        proc = subprocess.Popen(cmd, stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                env=env)
        # below the studio's priority: its start (an interpreter importing numpy, ~0.3 s of CPU)
        # ran alongside the window's first paint and took the GUI thread's core on a loaded
        # machine; afterwards it sleeps but for the few replies of each photograph
        with contextlib.suppress(AttributeError, OSError):  # no setpriority on Windows
            os.setpriority(os.PRIO_PROCESS, proc.pid, CHILD_NICENESS)
        try:
            url = _wait_for_url(proc, time.monotonic() + ready_timeout_s)
        except BaseException:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
            raise
    # stdout was read by its fd only, nothing is buffered; it says only "stopped" from now on,
    # stderr says what went wrong
    for stream, level in ((proc.stdout, logging.DEBUG), (proc.stderr, logging.WARNING)):
        if stream is not None:
            threading.Thread(target=_drain, args=(stream, proc.pid, level), daemon=True,
                             name=f"controller-{proc.pid}-output").start()
    log.info("virtual rig: controller process %d serves %s", proc.pid, url)
    return ControllerProcess(proc, url)


def open_virtual_rig(rig: Any, client_cls: Any, timeout: float = 1.0) -> tuple[Any, Any]:
    """The controller process for ``rig`` and a client to it that remembers what it showed.

    Returns (client, process); ``process.controller`` is that client (its ``led_state`` is what the
    virtual camera photographs). Off POSIX: the in-process controller's handle instead."""
    from pipeline.acquisition.virtual_camera import TrackedController

    if os.name != "posix":  # no select() on pipes there: the in-process controller, as before
        from pipeline.device import start_virtual_controller

        handle = start_virtual_controller(rig)
        try:
            return client_cls.open(handle.url, timeout=timeout), handle
        except BaseException:
            handle.stop()
            raise
    process = start_controller_process(rig)
    try:
        client = TrackedController(client_cls.open(process.url, timeout=timeout), rig.num_leds)
    except BaseException:
        process.stop()
        raise
    process.controller = client
    return client, process
