"""The capture loop as a generator: upload and verify patterns, then per image show, bracket, merge, write.

``run_capture`` yields a ``CaptureEvent`` after every step, and between images honours a
``CaptureToken`` (cancel, pause), so the studio runs it in a worker thread and the command
line simply iterates it. It resumes a session: images already on disk (and matching their
SHA-256) are not taken again; validation photographs the session records (docs/validation.md)
are taken after the images, the missing ones only. A lost device, a camera timeout or a full disk stop the
capture with a ``LumistageError`` that says how many images are safe and how to resume.

Timing and radiometry (docs/acquisition.md): after each pattern change the capture waits
the controller's settle time, every exposure is a whole number of PWM periods, each
pattern is metered on its own (``meter="per-pattern"``), a dark frame (LEDs off) is taken
once per exposure time and subtracted before the HDR merge, and a flat-field map divides
the result. Before the first image of a pattern session, a camera whose aperture the program
sets is stopped down until no pattern clips at the shortest exposure (``aperture``). The
choices are recorded in the manifest, so a resume keeps them.
"""

from __future__ import annotations

import contextlib
import errno
import math
import threading
import time
from collections.abc import Iterator, Sequence
from dataclasses import asdict, dataclass, replace
from typing import Any, Protocol

import numpy as np

from pipeline.acquisition.aperture import (
    choose_aperture,
    has_aperture,
    restore_aperture,
    shortest_bracket_exposure,
)
from pipeline.acquisition.camera import Camera
from pipeline.acquisition.clipping import clipped_note
from pipeline.acquisition.hdr import (
    DARK,
    SATURATED,
    BracketSettings,
    capture_bracket,
    merge_bracket,
    meter_exposure,
)
from pipeline.acquisition.session import MANIFEST, Session
from pipeline.acquisition.validation_lights import ValidationLights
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
    stage: str = "image"  # "verify" | "upload" | "aperture" | "meter" | "image" | "validation" | "done"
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
    """Shows image k of a session on the controller, uploading pattern groups as slots allow.

    Patterns and LED indices go out in controller-channel order (the rig's wiring); after
    every change it waits ``settle_s`` (unless told not to) so a frame sees only the new pattern."""

    def __init__(self, session: Session, controller: LedController, settle_s: float) -> None:
        self.session = session
        self.controller = controller
        rig = session.rig()
        self.patterns = rig.to_channels(session.patterns())
        self.kind = session.kind
        slots = getattr(controller.info(), "slots", len(self.patterns))
        self.group = max(1, int(slots))
        self.loaded: int | None = None
        self.settle_s = settle_s
        if self.kind == "olat":
            self.leds = [int(v) for v in rig.channel_of(session.manifest["olat"]["device_leds"])]
            self.value = int(session.manifest["olat"]["value"])

    def upload(self, group: int) -> None:
        chunk = self.patterns[group * self.group:(group + 1) * self.group]
        self.controller.upload_and_verify(np.ascontiguousarray(chunk))
        self.loaded = group

    def show(self, index: int) -> None:
        if self.kind == "olat":
            self.controller.set_leds([self.leds[index]], [self.value])
        else:
            group, slot = divmod(index, self.group)
            if self.loaded != group:
                self.upload(group)
            self.controller.show(slot)
        self.settle()

    def off(self) -> None:
        self.controller.all_off()
        self.settle()

    def settle(self) -> None:
        if self.settle_s > 0:
            time.sleep(self.settle_s)


@dataclass(frozen=True)
class CaptureOptions:
    """How a capture treats timing and radiometry (docs/acquisition.md); the defaults are the rules.

    ``pwm_sync``/``settle`` off break the timing rules on purpose (tests, the demo's comparisons);
    ``dark_frames``, ``flat_field`` and ``meter`` apply to a new session and are recorded, so a
    resume keeps what the session began with."""

    pwm_sync: bool = True
    settle: bool = True
    dark_frames: bool = True
    dark_average: int = 4  # dark frames averaged per exposure time (their noise adds to every image)
    flat_field: np.ndarray | None = None  # (H, W, 3) relative response, divided out of every image
    meter: str = "per-pattern"  # or "once" (the first pattern's exposure for all)
    meter_range: float = 64.0  # a pattern's exposure at most this times the first one's
    max_frames: int | None = None  # a new session's bracket: at most this many frames (1: no HDR)
    aperture: str = "auto"  # or "fixed": keep the camera's stop (a camera without aperture control: fixed)

    def validate(self) -> None:
        if self.meter not in ("per-pattern", "once"):
            raise LumistageError(f"metering must be 'per-pattern' or 'once', got {self.meter!r}")
        if self.aperture not in ("auto", "fixed"):
            raise LumistageError(f"aperture must be 'auto' or 'fixed', got {self.aperture!r}")
        if self.dark_average < 1 or not self.meter_range >= 1:
            raise LumistageError("dark_average must be >= 1 and meter_range >= 1")


def _led_timing(controller: LedController) -> tuple[float | None, float]:
    """(PWM period s or None, settle s) from the controller's INFO (defaults where it reports none)."""
    info = controller.info()
    hz = getattr(info, "pwm_hz", None)
    return (1.0 / float(hz) if hz else None), float(getattr(info, "settle_s", 0.0) or 0.0)


def _corrections(session: Session, options: CaptureOptions, size: tuple[int, int]) -> dict[str, Any]:
    """The session's corrections: recorded on its first image, kept by every resume."""
    rec = session.manifest.get("corrections")
    if rec is not None:
        return dict(rec)
    if session.completed():  # an older session resumed: its images were taken without them
        rec = {"dark_frames": False, "flat_field": None}
    else:
        rec = {"dark_frames": bool(options.dark_frames), "flat_field": None}
        if options.flat_field is not None:
            from pipeline.exr import write_exr
            from pipeline.fileio import sha256_file

            flat = np.asarray(options.flat_field, np.float32)
            w, h = size
            if flat.shape != (h, w, 3) or not np.all(np.isfinite(flat)) or flat.min() <= 0:
                raise LumistageError(f"the flat field must be ({h}, {w}, 3), finite and positive; got "
                                     f"{flat.shape}")
            write_exr(session.folder / "flat_field.exr", flat, {"lumistage_units": "relative response"})
            digest = sha256_file(session.folder / "flat_field.exr")
            rec["flat_field"] = {"file": "flat_field.exr", "sha256": digest}
    session.set_entry("corrections", rec)
    return rec


class _Darks:
    """Dark frames by exposure time: from the session, or taken (LEDs off) when first needed."""

    def __init__(self, session: Session, camera: Camera, display: _Display, average: int) -> None:
        self.session, self.camera, self.display, self.average = session, camera, display, average
        self.cache: dict[float, np.ndarray] = {}

    def frames(self, times: list[float]) -> list[np.ndarray]:
        need = [t for t in dict.fromkeys(times) if t not in self.cache and self.session.dark(t) is None]
        if need:
            self.display.off()
            for t in need:
                dark = np.mean([self.camera.capture(t) for _ in range(self.average)], axis=0)
                self.session.record_dark(t, dark, self.average)
        for t in times:
            if t not in self.cache:
                frame = self.session.dark(t)
                assert frame is not None
                self.cache[t] = frame
        return [self.cache[t] for t in times]


def _capture_validation(session: Session, camera: Camera, display: _Display, token: CaptureToken,
                        valid: np.ndarray, scale: float, period: float | None, darks: _Darks | None,
                        flat: np.ndarray | None) -> Iterator[CaptureEvent]:
    """The missing validation photographs (docs/validation.md): each light shown in controller
    order and left to settle, metered on its own (one LED is far dimmer than a pattern),
    bracketed in whole PWM periods, dark-subtracted and flat-fielded like the other images."""
    missing = session.validation_missing()
    if not missing:
        return
    lights = session.validation_lights()
    rig = session.rig()
    controller = display.controller
    n = len(lights)
    for index in missing:
        token.checkpoint()
        if lights.kinds[index] == "led":
            led = int(lights.leds[index])
            controller.set_leds([int(rig.channel_of([led])[0])], [int(lights.patterns[index, led])])
        else:  # each random pattern is uploaded into slot 0 and read back before it is shown
            pattern = rig.to_channels(lights.patterns[index:index + 1])
            controller.upload_and_verify(np.ascontiguousarray(pattern))
            display.loaded = None  # slot 0 no longer holds the session's first group
            controller.show(0)
        display.settle()
        base = meter_exposure(camera, valid, period_s=period)
        settings = BracketSettings(base_exposure_s=base, max_frames=6)
        frames, times = capture_bracket(camera, settings, valid, period)
        try:
            dark = darks.frames(times) if darks is not None else None
            hdr = merge_bracket(frames, times, settings.saturation_counts, settings.noise_floor_counts, dark)
            radiance = hdr.radiance if flat is None else hdr.radiance / flat
            session.record_validation_image(index, radiance * np.float32(scale), hdr.flags,
                                            hdr.exposures_s, camera.gain, hdr.count(SATURATED, valid),
                                            hdr.count(DARK, valid))
        except OSError as exc:
            raise _write_failure(exc, session, index, "validation photograph") from None
        done = n - len(session.validation_missing())
        yield CaptureEvent(done, n, f"validation photograph {index + 1}/{n} ({lights.kinds[index]}): "
                           f"{len(times)} exposures", "validation", index)


def _set_aperture(session: Session, camera: Camera, display: _Display, options: CaptureOptions,
                  bracket: BracketSettings | None, valid: np.ndarray, period: float | None,
                  token: CaptureToken) -> str | None:
    """The lens stop of the session: chosen before its first image (auto, patterns only: one LED
    of an OLAT session is far dimmer), recorded, and restored on every resume."""
    recorded = session.manifest.get("aperture")
    if recorded is not None or not has_aperture(camera):
        restore_aperture(camera, recorded, str(session.folder / MANIFEST))
        return None
    lens: Any = camera
    if options.aperture == "auto" and session.kind == "patterns" and not session.completed():
        saturation = (bracket or BracketSettings(base_exposure_s=1.0)).saturation_counts
        shortest = shortest_bracket_exposure(camera, period, bracket, options.max_frames)

        def show(index: int) -> None:  # a cancel or pause is honoured between the check's frames too
            token.checkpoint()
            display.show(index)

        choice = choose_aperture(camera, show, range(session.num_images), valid, shortest, saturation)
        session.set_entry("aperture", choice.record())
        return choice.message()
    session.set_entry("aperture", {"f_number": float(lens.f_number), "mode": "fixed"})
    return None


DISK_FULL = (errno.ENOSPC, errno.EDQUOT)  # no space left, or the user's quota used up


def _write_failure(exc: OSError, session: Session, index: int, what: str = "image") -> LumistageError:
    done = len(session.completed())
    why = "the disk is full" if exc.errno in DISK_FULL else str(exc)
    return LumistageError(f"could not write {what} {index} of {session.folder}: {why}; the {done} images "
                          "already written are intact; free space and run the capture again with --resume")


def run_capture(session: Session, camera: Camera, controller: LedController, *,
                bracket: BracketSettings | None = None, token: CaptureToken | None = None,
                olat_headroom: float = 4.0, validation: ValidationLights | None = None,
                options: CaptureOptions | None = None) -> Iterator[CaptureEvent]:
    """Capture every missing image of ``session``; yields progress; resumable at any point.

    ``validation``: lights to add to the session's validation photographs (with the lock
    held; ``Session.add_validation``), then captured with any missing ones. ``options``: the
    timing and radiometric choices of a new session (docs/acquisition.md)."""
    token = token or CaptureToken()
    options = options or CaptureOptions()
    options.validate()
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
        if validation is not None:
            session.add_validation(validation)
        problems = session.verify(repair=True)
        for p in problems:
            yield CaptureEvent(len(session.completed()), total, f"will retake: {p}", "verify")
        _, valid = session.pixel_positions()
        period, settle = _led_timing(controller)
        if period is not None:
            session.set_entry("timing", {"pwm_hz": 1.0 / period, "settle_s": settle,
                                         "exposures": "whole PWM periods" if options.pwm_sync else "free",
                                         "waits_for_settle": options.settle})
        period = period if options.pwm_sync else None
        display = _Display(session, controller, settle if options.settle else 0.0)
        corrections = _corrections(session, options, (w, h))
        flat = session.flat_field()
        darks = _Darks(session, camera, display, options.dark_average) if corrections["dark_frames"] else None
        try:
            if session.kind == "patterns" and session.missing():
                yield CaptureEvent(len(session.completed()), total, f"uploading {total} patterns", "upload")
                display.upload(0)
            message = _set_aperture(session, camera, display, options, bracket, valid, period, token)
            if message:
                yield CaptureEvent(len(session.completed()), total, message, "aperture")
            if session.manifest.get("exposure") is None:
                meter_index = 0 if session.kind == "patterns" else _olat_meter_led(session)
                display.show(meter_index)
                base = meter_exposure(camera, valid, period_s=period)
                if session.kind == "olat" and options.meter == "once":
                    base = min(base * olat_headroom, camera.max_exposure_s)
                settings = bracket or BracketSettings(base_exposure_s=base)
                if bracket is None and session.kind == "olat":
                    settings = BracketSettings(base_exposure_s=base, max_frames=6)
                if options.max_frames is not None:
                    settings = replace(settings, min_frames=min(settings.min_frames, options.max_frames),
                                       max_frames=options.max_frames)
                settings.validate()
                session.set_exposure(asdict(settings))
                session.set_entry("metering", {"mode": options.meter, "range": options.meter_range})
                yield CaptureEvent(len(session.completed()), total,
                                   f"metered {settings.base_exposure_s:.4g} s", "meter")
            settings = BracketSettings(**session.manifest["exposure"])
            metering = session.manifest.get("metering") or {"mode": "once"}  # older sessions: once
            scale = 1.0 / camera.counts_per_unit_s
            last = settings.base_exposure_s
            for index in session.missing():
                token.checkpoint()
                display.show(index)
                base = None
                if metering["mode"] == "per-pattern":
                    base = last = meter_exposure(camera, valid, start_s=last, period_s=period,
                                                 max_s=settings.base_exposure_s * float(metering["range"]))
                frames, times = capture_bracket(camera, settings, valid, period, base)
                try:
                    dark = darks.frames(times) if darks is not None else None
                    hdr = merge_bracket(frames, times, settings.saturation_counts,
                                        settings.noise_floor_counts, dark)
                    radiance = hdr.radiance if flat is None else hdr.radiance / flat
                    lost = hdr.count(SATURATED, valid)
                    session.record_image(index, radiance * np.float32(scale), hdr.flags, hdr.exposures_s,
                                         camera.gain, lost, hdr.count(DARK, valid))
                except OSError as exc:
                    raise _write_failure(exc, session, index) from None
                message = f"image {index + 1}/{total}: {len(times)} exposures"
                if lost:
                    message += f", {lost:,} sample pixels saturated even at {min(times) * 1e3:.3g} ms"
                yield CaptureEvent(len(session.completed()), total, message, "image", index)
            yield from _capture_validation(session, camera, display, token, valid, scale, period, darks, flat)
        except DeviceError as exc:
            _safe_all_off(controller)
            raise DeviceError(f"{exc}; {session.folder} keeps {len(session.completed())} of {total} images "
                              f"and {len(session.validation_records())} of {session.validation_count} "
                              "validation photographs: run the capture again with --resume") from None
        except CancelledError:
            _safe_all_off(controller)
            raise
        _safe_all_off(controller)
        session.mark_complete()
        note = clipped_note(session, int(np.count_nonzero(valid)))
        done = f"session complete: {session.folder}" + (f"; {note}" if note else "")
        yield CaptureEvent(total, total, done, "done")
    finally:
        session.release_lock()
