"""Choosing the lens stop before a pattern capture, so no highlight clips at the shortest exposure.

HDR bracketing ends at one PWM period (a shorter frame would see the PWM's phase), so a
pattern that saturates sample pixels there loses those measurements for good: they are
often a sharp highlight's own (docs/acquisition.md, "Clipped highlights"). A camera whose
aperture the program sets (``ApertureControl``) is opened fully before the first image,
then stopped down a full stop at a time until no pattern saturates a sample pixel at that
floor, or at the last frame of a bracket from a fixed exposure (a camera kept open between
sessions, as the studio's is, starts wide open again). Less light per exposure costs only
time: per-pattern metering lengthens each pattern's exposures to the same signal. The stop
is recorded in the manifest, so a resume and the validation photographs use the same one.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable
from dataclasses import dataclass
from typing import Any

import numpy as np

from pipeline.acquisition.camera import ApertureControl, Camera
from pipeline.acquisition.geometry import SampleRegion, pixel_positions
from pipeline.acquisition.hdr import BracketSettings, whole_periods
from pipeline.errors import FileFormatError, LumistageError


@dataclass(frozen=True)
class ApertureChoice:
    f_number: float
    start_f_number: float
    floor_s: float  # the shortest frame the session's brackets take: what was checked for clipping
    clipped_images: int  # images still saturating sample pixels at the floor, at ``f_number``
    clipped_pixels: int  # the most sample pixels one of them saturates there

    def record(self) -> dict[str, Any]:
        return {"f_number": self.f_number, "mode": "auto", "start_f_number": self.start_f_number,
                "floor_s": self.floor_s, "clipped_images": self.clipped_images,
                "clipped_pixels": self.clipped_pixels}

    def message(self) -> str:
        stops = ""
        if self.f_number != self.start_f_number:
            stops = f", stopped down from f/{self.start_f_number:g}"
        if not self.clipped_images:
            return (f"aperture f/{self.f_number:g}{stops}: no pattern saturates a sample pixel at "
                    f"{self.floor_s * 1e3:.3g} ms, the shortest exposure")
        return (f"aperture f/{self.f_number:g}{stops}, the lens' smallest stop: {self.clipped_images} "
                f"patterns still saturate up to {self.clipped_pixels:,} sample pixels at "
                f"{self.floor_s * 1e3:.3g} ms; lower the gain or add a neutral-density filter")


def has_aperture(camera: Camera) -> bool:
    return isinstance(camera, ApertureControl) and len(camera.f_numbers) > 0


def floor_exposure(camera: Camera, period_s: float | None) -> float:
    """The shortest exposure a bracket takes: one PWM period (the camera's shortest without PWM)."""
    return max(whole_periods(camera.min_exposure_s, period_s), camera.min_exposure_s)


def saturated_sample_pixels(frame: np.ndarray, valid: np.ndarray, saturation_counts: float) -> int:
    """Sample pixels (``valid`` (H, W)) with any channel at or above ``saturation_counts``."""
    return int(np.count_nonzero(np.any(frame >= saturation_counts, axis=-1) & valid))


def shortest_bracket_exposure(camera: Camera, period_s: float | None, fixed: BracketSettings | None = None,
                              max_frames: int | None = None) -> float:
    """The shortest frame a bracket takes: the floor (a metered bracket reaches it), or for a
    ``fixed`` bracket from the user's exposure its last frame, base / ratio^(frames - 1), if that is
    longer; ``max_frames`` overrides the bracket's own."""
    floor = floor_exposure(camera, period_s)
    if fixed is None:
        return floor
    frames = fixed.max_frames if max_frames is None else max_frames
    return max(floor, whole_periods(fixed.base_exposure_s / fixed.ratio ** (frames - 1), period_s))


def choose_aperture(camera: Camera, show: Callable[[int], None], images: Iterable[int], valid: np.ndarray,
                    shortest_s: float, saturation_counts: float) -> ApertureChoice:
    """Open ``camera`` fully, then stop it down until no image (``show(i)`` lights it) saturates a
    sample pixel at ``shortest_s``, the shortest frame its bracket takes (``shortest_bracket_exposure``).

    Each image is photographed once at that exposure; after a stop down only those that
    still clipped are taken again (less light cannot make another one clip)."""
    if not has_aperture(camera):
        raise LumistageError("this camera's aperture cannot be set by the program")
    lens: Any = camera
    stops = tuple(float(f) for f in lens.f_numbers)
    start = stops[0]
    lens.set_f_number(start)

    def clipped(indices: Iterable[int]) -> dict[int, int]:
        found = {}
        for i in indices:
            show(i)
            n = saturated_sample_pixels(np.asarray(camera.capture(shortest_s)), valid, saturation_counts)
            if n:
                found[i] = n
        return found

    still = clipped(images)
    k = 0
    while still and k + 1 < len(stops):
        k += 1
        lens.set_f_number(stops[k])
        still = clipped(sorted(still))
    return ApertureChoice(stops[k], start, shortest_s, len(still), max(still.values(), default=0))


def choose_aperture_for_lit(camera: Camera, region: SampleRegion | None,
                            period_s: float | None) -> ApertureChoice | None:
    """What ``choose_aperture`` chooses for what the LEDs show now (a preview's one pattern), at the
    floor exposure, over the sample pixels of ``region`` (the rig's sample region; None: the
    default one) as ``camera.model`` sees them; None for a camera whose aperture the program does
    not set."""
    if not has_aperture(camera):
        return None
    lens: Any = camera
    _, valid = pixel_positions(lens.model, camera.width, camera.height, region)
    return choose_aperture(camera, lambda _index: None, [0], valid, floor_exposure(camera, period_s),
                           BracketSettings(base_exposure_s=1.0).saturation_counts)


def restore_aperture(camera: Camera, recorded: Any, where: str) -> None:
    """Set the stop a session recorded (a resume keeps it); nothing for a camera without control.

    ``where``: the session's manifest, named in the error when the record is unreadable."""
    if recorded is None or not has_aperture(camera):
        return
    try:
        f_number = float(recorded["f_number"])
    except (KeyError, TypeError, ValueError):
        raise FileFormatError(where, "aperture", f"{recorded!r} has no readable f_number") from None
    lens: Any = camera
    try:
        lens.set_f_number(f_number)
    except LumistageError as exc:
        raise LumistageError(f"{where} records its images at f/{f_number:g}, which this camera cannot "
                             f"set: {exc}") from None
