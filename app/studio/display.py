"""Whether there is a screen to open the studio on, and the headless fallback for self-tests.

On Linux, Qt's default platform (xcb) aborts the whole process when there is no X server;
checking first turns that into one line saying what to do. Elsewhere there is always a
screen. The self-test and the test suite run on Qt's ``offscreen`` platform instead (GL
through EGL, widgets/gl_renderer.py), so they need no X server at all.
"""

from __future__ import annotations

import os
import sys

from pipeline.errors import LumistageError

NO_DISPLAY = ("no display to open the studio on (DISPLAY and WAYLAND_DISPLAY are unset): start it from "
              "a desktop session, with ssh -X, or under xvfb-run; `lumistage studio --self-test DIR` "
              "runs without one")


def display_available() -> bool:
    if not sys.platform.startswith("linux") or os.environ.get("QT_QPA_PLATFORM"):
        return True
    return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


def require_display() -> None:
    """Raise a clear LumistageError instead of letting Qt abort without a screen."""
    if not display_available():
        raise LumistageError(NO_DISPLAY)


def offscreen_when_headless() -> None:
    """Run Qt on its offscreen platform when there is no screen (self-test, tests)."""
    if not display_available():
        os.environ["QT_QPA_PLATFORM"] = "offscreen"
