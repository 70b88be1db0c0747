"""What a real sensor and real LEDs add to the virtual camera's ideal image (docs/acquisition.md).

* **LED timing.** Every LED is driven by 8-bit PWM: at duty d it is on for the first
  d·T of each period T (edge-aligned, one clock for all channels), and a new pattern
  replaces the old one ``settle_s`` after the change. A pixel row integrates the light
  over its own exposure window; with a rolling shutter row r opens ``r · line_time_s``
  after row 0, and the PWM phase at row 0 differs from frame to frame. An exposure of a
  whole number of periods integrates exactly d·E whatever the phase; any other length
  gives rows a different share of "on" time (banding) and frames a different level
  (flicker), and a frame opened before the settle time sees part of the old pattern.
* **Sensor effects** (``SensorEffects``): a black-level pedestal in counts, dark current
  (electrons per second, so it grows with the exposure) with per-pixel non-uniformity,
  per-pixel photo-response non-uniformity (fixed-pattern noise) and lens vignetting
  (cos⁴ of the field angle, natural vignetting). Each is off at zero.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class LedTiming:
    """The LEDs' PWM frequency and settle time (what the controller's INFO reports)."""

    pwm_hz: float
    settle_s: float = 0.0

    @property
    def period_s(self) -> float:
        return 1.0 / self.pwm_hz


@dataclass(frozen=True)
class SensorEffects:
    """Sensor non-idealities of the virtual camera; the defaults are those of a typical 12-bit
    machine-vision CCD/CMOS at room temperature (each switched off by a zero)."""

    black_level_counts: float = 60.0  # pedestal added to every pixel (Grasshopper-class: ~1.5 % of 12 bits)
    dark_current_e_s: float = 50.0  # mean dark current, electrons per second of exposure
    dark_nonuniformity: float = 0.4  # relative spread (log-normal sigma) of the per-pixel dark current
    prnu: float = 0.01  # photo-response non-uniformity: per-pixel gain, relative std
    vignetting_power: float = 4.0  # falloff cos(field angle) ** power (4: natural vignetting)

    @classmethod
    def off(cls) -> SensorEffects:
        return cls(0.0, 0.0, 0.0, 0.0, 0.0)

    @property
    def enabled(self) -> bool:
        return any(v != 0 for v in vars(self).values())


def fixed_pattern(effects: SensorEffects, shape: tuple[int, int], seed: int
                  ) -> tuple[np.ndarray, np.ndarray]:
    """Per-pixel (gain (H, W, 1), dark-current factor (H, W, 1)): the sensor's fixed pattern.

    Drawn once from the camera's seed (a sensor keeps its pattern); the dark factor has mean 1."""
    rng = np.random.default_rng([seed, 0x5E_4502])
    gain = 1.0 + effects.prnu * rng.standard_normal((*shape, 1))
    s = effects.dark_nonuniformity
    dark = np.exp(s * rng.standard_normal((*shape, 1)) - s * s / 2)
    return gain.astype(np.float32), dark.astype(np.float32)


def vignetting(effects: SensorEffects, K: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """(H, W, 1) relative illumination cos(θ)^power, θ the angle of each pixel's ray to the axis."""
    h, w = shape
    u, v = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)
    x = (u - 0.5 - K[0, 2]) / K[0, 0]
    y = (v - 0.5 - K[1, 2]) / K[1, 1]
    cos = 1.0 / np.sqrt(1.0 + x * x + y * y)
    return (cos ** effects.vignetting_power)[..., None].astype(np.float32)


def _on_time(duty: np.ndarray, t: np.ndarray, period: float) -> np.ndarray:
    """∫₀ᵗ of an edge-aligned PWM of ``duty`` (c,), at times ``t`` (rows, 1): (rows, c) seconds."""
    n = np.floor(t / period)
    return n * duty * period + np.minimum(t - n * period, duty * period)


def is_whole_periods(exposure_s: float, timing: LedTiming, rel_tol: float = 1e-9) -> bool:
    """Whether ``exposure_s`` is a whole number (at least one) of PWM periods."""
    n = exposure_s / timing.period_s
    return round(n) >= 1 and abs(n - round(n)) <= rel_tol * n


def row_duties(previous: np.ndarray, current: np.ndarray, since_change_s: float, exposure_s: float,
               timing: LedTiming, phase_s: float, rows: int, line_time_s: float) -> np.ndarray:
    """Mean LED duty each row saw over its exposure window: (rows, c).

    Row r's window opens ``since_change_s + r·line_time_s`` after the pattern changed; before
    ``timing.settle_s`` the LEDs still show ``previous``. ``phase_s`` is the PWM phase at the
    change (in [0, T)). Equals ``current`` in every row once settled and E = n·T."""
    period = timing.period_s
    start = since_change_s + line_time_s * np.arange(rows, dtype=np.float64)[:, None]
    end = start + exposure_s
    split = np.clip(timing.settle_s, start, end)
    on = (_on_time(previous, split + phase_s, period) - _on_time(previous, start + phase_s, period)
          + _on_time(current, end + phase_s, period) - _on_time(current, split + phase_s, period))
    return on / exposure_s
