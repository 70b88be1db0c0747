"""The capture loop as a generator: upload and verify patterns, then per image show, bracket, merge, write.

``run_capture`` yields a ``CaptureEvent`` after every step, and between images honours a
``CaptureToken`` (cancel, pause), so the studio runs it in a worker thread and the command
line simply iterates it. It resumes a session: images already on disk (and matching their
SHA-256) are not taken again. A lost device, a camera timeout or a full disk stop the
capture with a ``LumistageError`` that says how many images are safe and how to resume.
"""

from __future__ import annotations

import contextlib
import errno
import math
import threading
from collections.abc import Iterator, Sequence
from dataclasses import asdict, dataclass
from typing import Any, Protocol

import numpy as np

from pipeline.acquisition.camera import Camera
from pipeline.acquisition.hdr import (
    DARK,
    SATURATED,
    BracketSettings,
    capture_bracket,
    merge_bracket,
    meter_exposure,
)
from pipeline.acquisition.session import Session
from pipeline.errors import CancelledError, DeviceError, LumistageError


class LedController(Protocol):
    """The part of interface C (``pipeline.device`` client) that capture uses."""

    def info(self) -> Any: ...
    def upload_and_verify(self, patterns: np.ndarray, progress: Any = None) -> None: ...
    def show(self, slot: int) -> None: ...
    def set_leds(self, indices: Sequence[int], values: Sequence[int]) -> None: ...
    def all_off(self) -> None: ...


@dataclass(frozen=True)
class CaptureEvent:
    done: int
    total: int
    message: str
    stage: str = "image"  # "verify" | "upload" | "meter" | "image" | "done"
    index: int | None = None


class CaptureToken:
    """Cancel and pause requests from another thread, honoured between images."""

    def __init__(self) -> None:
        self._cancel = threading.Event()
        self._running = threading.Event()
        self._running.set()

    def cancel(self) -> None:
        self._cancel.set()
        self._running.set()

    def pause(self) -> None:
        self._running.clear()

    def resume(self) -> None:
        self._running.set()

    @property
    def cancelled(self) -> bool:
        return self._cancel.is_set()

    @property
    def paused(self) -> bool:
        return not self._running.is_set()

    def checkpoint(self) -> None:
        """Block while paused; raise ``CancelledError`` once cancelled."""
        while not self._running.wait(0.1):
            pass
        if self._cancel.is_set():
            raise CancelledError("capture cancelled; completed images are kept (resume with --resume)")


def _safe_all_off(controller: LedController) -> None:
    with contextlib.suppress(LumistageError):
        controller.all_off()


def _olat_meter_led(session: Session) -> int:
    """Position in the OLAT list of the LED most nearly overhead (brightest diffuse light)."""
    rig = session.rig()
    leds = np.asarray(session.manifest["olat"]["device_leds"])
    pos = rig.positions[leds]
    return int(np.argmax(pos[:, 2] / np.linalg.norm(pos, axis=1)))


class _Display:
    """Shows image k of a session on the controller, uploading pattern groups as slots allow."""

    def __init__(self, session: Session, controller: LedController) -> None:
        self.session = session
        self.controller = controller
        self.patterns = session.patterns()
        self.kind = session.kind
        slots = getattr(controller.info(), "slots", len(self.patterns))
        self.group = max(1, int(slots))
        self.loaded: int | None = None
        if self.kind == "olat":
            self.leds = [int(v) for v in session.manifest["olat"]["device_leds"]]
            self.value = int(session.manifest["olat"]["value"])

    def upload(self, group: int) -> None:
        chunk = self.patterns[group * self.group:(group + 1) * self.group]
        self.controller.upload_and_verify(np.ascontiguousarray(chunk))
        self.loaded = group

    def show(self, index: int) -> None:
        if self.kind == "olat":
            self.controller.set_leds([self.leds[index]], [self.value])
            return
        group, slot = divmod(index, self.group)
        if self.loaded != group:
            self.upload(group)
        self.controller.show(slot)


DISK_FULL = (errno.ENOSPC, errno.EDQUOT)  # no space left, or the user's quota used up


def _write_failure(exc: OSError, session: Session, index: int) -> LumistageError:
    done = len(session.completed())
    why = "the disk is full" if exc.errno in DISK_FULL else str(exc)
    return LumistageError(f"could not write image {index} of {session.folder}: {why}; the {done} images "
                          "already written are intact; free space and run the capture again with --resume")


def run_capture(session: Session, camera: Camera, controller: LedController, *,
                bracket: BracketSettings | None = None, token: CaptureToken | None = None,
                olat_headroom: float = 4.0) -> Iterator[CaptureEvent]:
    """Capture every missing image of ``session``; yields progress; resumable at any point."""
    token = token or CaptureToken()
    total = session.num_images
    w, h = session.image_size()
    if (camera.width, camera.height) != (w, h):
        raise LumistageError(f"camera delivers {camera.width}x{camera.height} images but session "
                             f"{session.folder} holds {w}x{h}")
    if not 0 < camera.counts_per_unit_s < math.inf:  # radiance = counts / this: a zero or negative gain
        raise LumistageError(f"camera counts_per_unit_s is {camera.counts_per_unit_s} (gain {camera.gain}); "
                             "it must be positive")
    session.acquire_lock()
    try:
        problems = session.verify(repair=True)
        for p in problems:
            yield CaptureEvent(len(session.completed()), total, f"will retake: {p}", "verify")
        _, valid = session.pixel_positions()
        display = _Display(session, controller)
        try:
            if session.kind == "patterns":
                yield CaptureEvent(len(session.completed()), total, f"uploading {total} patterns", "upload")
                display.upload(0)
            if session.manifest.get("exposure") is None:
                meter_index = 0 if session.kind == "patterns" else _olat_meter_led(session)
                display.show(meter_index)
                base = meter_exposure(camera, valid)
                if session.kind == "olat":
                    base = min(base * olat_headroom, camera.max_exposure_s)
                settings = bracket or BracketSettings(base_exposure_s=base)
                if bracket is None and session.kind == "olat":
                    settings = BracketSettings(base_exposure_s=base, max_frames=6)
                settings.validate()
                session.set_exposure(asdict(settings))
                yield CaptureEvent(len(session.completed()), total,
                                   f"metered {settings.base_exposure_s:.4g} s", "meter")
            settings = BracketSettings(**session.manifest["exposure"])
            scale = 1.0 / camera.counts_per_unit_s
            for index in session.missing():
                token.checkpoint()
                display.show(index)
                frames, times = capture_bracket(camera, settings, valid)
                hdr = merge_bracket(frames, times, settings.saturation_counts, settings.noise_floor_counts)
                try:
                    session.record_image(index, hdr.radiance * np.float32(scale), hdr.flags, hdr.exposures_s,
                                         camera.gain, hdr.count(SATURATED, valid), hdr.count(DARK, valid))
                except OSError as exc:
                    raise _write_failure(exc, session, index) from None
                yield CaptureEvent(len(session.completed()), total,
                                   f"image {index + 1}/{total}: {len(times)} exposures", "image", index)
        except DeviceError as exc:
            _safe_all_off(controller)
            raise DeviceError(f"{exc}; {session.folder} keeps {len(session.completed())} of {total} images: "
                              "run the capture again with --resume") from None
        except CancelledError:
            _safe_all_off(controller)
            raise
        _safe_all_off(controller)
        session.mark_complete()
        yield CaptureEvent(total, total, f"session complete: {session.folder}", "done")
    finally:
        session.release_lock()
