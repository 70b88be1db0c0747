"""Whether there is a screen to open the studio on, and the headless fallback for self-tests.

On Linux, Qt's default platform (xcb) aborts the whole process when there is no X server;
checking first turns that into one line saying what to do. Elsewhere there is always a
screen. The self-test and the test suite run on Qt's ``offscreen`` platform instead (GL
through EGL, widgets/gl_renderer.py), so they need no X server at all.
"""

from __future__ import annotations

import os
import re
import socket
import sys
from pathlib import Path

from pipeline.errors import LumistageError

NO_DISPLAY = ("no display to open the studio on (DISPLAY and WAYLAND_DISPLAY are unset): start it from "
              "a desktop session, with ssh -X, or under xvfb-run; `lumistage studio --self-test DIR` "
              "runs without one")


X11_SOCKETS = Path("/tmp/.X11-unix")
_X_DISPLAY = re.compile(r"^(?P<host>[^:]*):(?P<number>\d+)(\.\d+)?$")


def x_server_answers(display: str, timeout_s: float = 1.0) -> bool | None:
    """Whether an X server accepts connections at ``display`` (':0', 'localhost:10.0'); None
    when the name is not one this can check (then Qt is left to try). A stale DISPLAY (a closed
    ssh -X session, an Xvfb that was stopped) makes Qt's xcb platform abort the process."""
    match = _X_DISPLAY.match(display)
    if match is None:
        return None
    host, number = match["host"], int(match["number"])
    if host in ("", "unix"):
        path = X11_SOCKETS / f"X{number}"
        # the server listens on the socket file and, on Linux, on the same name in the abstract
        # namespace (a container may see only one of the two)
        return any(_unix_connects(address, timeout_s) for address in (str(path), "\0" + str(path)))
    try:
        with socket.create_connection((host, 6000 + number), timeout=timeout_s):
            return True
    except OSError:
        return False


def _unix_connects(address: str, timeout_s: float) -> bool:
    with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as s:
        s.settimeout(timeout_s)
        try:
            s.connect(address)
        except OSError:
            return False
    return True


def display_problem() -> str | None:
    """What keeps the studio from opening a window here, or None."""
    if not sys.platform.startswith("linux") or os.environ.get("QT_QPA_PLATFORM"):
        return None
    display, wayland = os.environ.get("DISPLAY"), os.environ.get("WAYLAND_DISPLAY")
    if not display and not wayland:
        return NO_DISPLAY
    if wayland:
        return None  # Qt tries Wayland first where the session has it
    if x_server_answers(display) is False:
        return (f"no X server answers on DISPLAY={display} (a closed ssh -X session or a stopped "
                "Xvfb?): start the studio from a desktop session, or unset DISPLAY and run "
                "`lumistage studio --self-test DIR`, which needs no display")
    return None


def display_available() -> bool:
    return display_problem() is None


def require_display() -> None:
    """Raise a clear LumistageError instead of letting Qt abort without a screen."""
    problem = display_problem()
    if problem is not None:
        raise LumistageError(problem)


def offscreen_when_headless() -> None:
    """Run Qt on its offscreen platform when there is no screen (self-test, tests)."""
    if not display_available():
        os.environ["QT_QPA_PLATFORM"] = "offscreen"
