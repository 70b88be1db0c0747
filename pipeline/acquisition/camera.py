"""The camera interface every backend implements (virtual, OpenCV UVC, GenICam over GenTL).

A camera delivers raw sensor counts on a 12-bit scale (0 .. 4095) as float32 (H, W, 3),
linear in scene radiance except where the backend says otherwise. ``counts_per_unit_s``
is the radiometric factor: counts per second of exposure per unit of lumitexel radiance
at the current gain, so ``counts / (exposure_s * counts_per_unit_s)`` is in lumitexel
units. Backends raise ``DeviceError`` on a timeout or a lost camera. A camera whose lens
aperture the program can set (the virtual camera; a motorised iris) also implements
``ApertureControl``; its ``counts_per_unit_s`` follows the stop. This module holds only the
interface: the backends import it, never the other way round.
"""

from __future__ import annotations

from typing import Any, Protocol, runtime_checkable

SENSOR_BITS = 12
FULL_SCALE = float(2**SENSOR_BITS - 1)


@runtime_checkable
class Camera(Protocol):
    width: int
    height: int
    gain: float
    min_exposure_s: float
    max_exposure_s: float

    @property
    def counts_per_unit_s(self) -> float: ...

    def capture(self, exposure_s: float) -> Any:
        """One frame (H, W, 3) float32 of raw counts in [0, FULL_SCALE] at this exposure."""

    def describe(self) -> dict[str, Any]:
        """What the session manifest records about this camera (kind, model, settings)."""

    def close(self) -> None: ...



@runtime_checkable
class ApertureControl(Protocol):
    """A lens aperture the capture may stop down (``pipeline.acquisition.aperture``)."""

    f_number: float
    f_numbers: tuple[float, ...]  # the lens' stops, widest first

    def set_f_number(self, f_number: float) -> None:
        """Set the stop (one of ``f_numbers``); ``counts_per_unit_s`` changes with it."""
