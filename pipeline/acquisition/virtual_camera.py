"""The virtual camera: photographs a synthetic SVBRDF sample under the LEDs currently shown.

Eq. 3 is linear in the LED intensities, so each pixel's lumitexel bases (diffuse and
specular per unit albedo, ``pipeline.physics.lumitexel.lumitexel_terms``) are computed once; an
image under any LED state I is then ``rho_d,ch (Md I) + rho_s,ch (Ms I)`` per channel.
Each pixel shows the sample texel its centre ray hits (nearest texel); rays that miss the
sample's extent see black. The sensor model: electrons = radiance x exposure x
``electrons_per_unit_s`` (Poisson shot noise), plus Gaussian read noise, times the
gain-dependent conversion factor, rounded and clipped to 12 bits. The lens has an aperture
the capture may set (``F_STOPS``): each full stop down halves the light, and
``counts_per_unit_s`` with it. Optional realism
(``pipeline.acquisition.sensor_model``): the LEDs' PWM and settle time integrated over each
row's exposure window (``led_timing`` with ``led_timeline``), and a black level, dark
current, fixed-pattern noise and vignetting (``effects``).

For calibration tests the camera may carry a colour crosstalk matrix and a response scale
that the pipeline does not know (``true_color_matrix``, ``true_response``): the nominal
``counts_per_unit_s`` it reports stays that of an ideal camera.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from pipeline.acquisition.camera import FULL_SCALE
from pipeline.acquisition.geometry import PinholeCamera
from pipeline.acquisition.sensor_model import (
    LedTiming,
    SensorEffects,
    fixed_pattern,
    is_whole_periods,
    row_duties,
    vignetting,
)
from pipeline.errors import DeviceError, LumistageError
from pipeline.maps.svbrdf import SvbrdfMaps
from pipeline.physics.rig import Rig

BASIS_BUDGET_BYTES = 1 << 31
# The lens' marked full stops, widest first; ``electrons_per_unit_s`` is the light at the widest.
# Marked numbers are rounded (f/5.6 is 4·√2 = 5.66): stop k down passes exactly 2^-k of it.
F_STOPS = (4.0, 5.6, 8.0, 11.0, 16.0, 22.0, 32.0)


def stop_transmission(f_number: float) -> float:
    """The light the lens passes at ``f_number`` (one of ``F_STOPS``), relative to the widest stop."""
    if f_number not in F_STOPS:
        marks = ", ".join(f"f/{f:g}" for f in F_STOPS)
        raise LumistageError(f"the virtual camera's lens has no stop f/{f_number:g}; it has {marks}")
    return 2.0 ** -F_STOPS.index(f_number)


@dataclass(frozen=True)
class SensorNoise:
    """Sensor constants of the virtual camera; ``enabled=False`` gives noiseless images."""

    full_well_e: float = 10000.0  # electrons at full scale for gain 1
    read_noise_e: float = 3.0
    electrons_per_unit_s: float = 1.0e5  # per lumitexel unit per second of exposure
    enabled: bool = True


def sensor_counts(radiance: np.ndarray, exposure_s: float, noise: SensorNoise, gain: float,
                  rng: np.random.Generator) -> np.ndarray:
    """12-bit counts of a radiance image: shot and read noise, conversion, rounding, clipping."""
    electrons = np.maximum(radiance, 0) * (exposure_s * noise.electrons_per_unit_s)
    if noise.enabled:
        electrons = rng.poisson(np.minimum(electrons, 1e9)).astype(np.float64)
        electrons += rng.normal(0.0, noise.read_noise_e, electrons.shape)
    counts = electrons * (FULL_SCALE / noise.full_well_e * gain)
    if noise.enabled:
        counts = np.round(counts)
    return np.clip(counts, 0, FULL_SCALE).astype(np.float32)


def _texel_lookup(maps: SvbrdfMaps, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Row and column of the texel under each point (N, 2), and whether it is on the map."""
    h, w = maps.shape
    x0, y0, x1, y1 = maps.extent_mm
    col = np.floor((xy[:, 0] - x0) / (x1 - x0) * w).astype(int)
    row = np.floor((y1 - xy[:, 1]) / (y1 - y0) * h).astype(int)
    inside = (col >= 0) & (col < w) & (row >= 0) & (row < h)
    return np.clip(row, 0, h - 1), np.clip(col, 0, w - 1), inside


class VirtualCamera:
    """Renders ``sample`` seen by the rig camera under ``led_state()`` (c,) in [0, 1]."""

    kind = "virtual"

    def __init__(self, rig: Rig, sample: SvbrdfMaps, led_state: Callable[[], np.ndarray], *,
                 noise: SensorNoise | None = None, seed: int = 0, binning: int = 1, gain: float = 1.0,
                 camera_model: PinholeCamera | None = None, true_color_matrix: np.ndarray | None = None,
                 true_response: float = 1.0, timeout_after: int | None = None,
                 realtime: bool = False, effects: SensorEffects | None = None,
                 led_timing: LedTiming | None = None,
                 led_timeline: Callable[[], tuple[np.ndarray, np.ndarray, float]] | None = None,
                 line_time_s: float = 10e-6, sensor_id: int = 0, f_number: float = F_STOPS[0]) -> None:
        import torch

        from pipeline.physics.lumitexel import RigTensors, lumitexel_terms

        if binning < 1:
            raise LumistageError(f"camera binning must be >= 1, got {binning}")
        if not 0 < gain < math.inf:  # counts per unit radiance scale with it; capture divides by them
            raise LumistageError(f"camera gain must be a positive number, got {gain}")
        if not 0 < true_response < math.inf:
            raise LumistageError(f"camera true_response must be a positive number, got {true_response}")
        if seed < 0:
            raise LumistageError(f"camera noise seed must be >= 0, got {seed}")
        model = camera_model or PinholeCamera.from_rig(rig.camera)
        self.width = max(1, model.width // binning)
        self.height = max(1, model.height // binning)
        self.model = model.resized(self.width, self.height)
        self.rig = rig
        self.sample = sample
        self.led_state = led_state
        self.noise = noise or SensorNoise()
        self.gain = float(gain)
        self.f_numbers = F_STOPS
        self.set_f_number(f_number)
        self.binning = binning
        self.seed = seed
        self.min_exposure_s = 1e-6
        self.max_exposure_s = 30.0
        self._rng = np.random.default_rng(seed)
        self._mix = np.eye(3) if true_color_matrix is None else np.asarray(true_color_matrix, float)
        self._true_response = float(true_response)
        self._timeout_after = timeout_after
        self._frames = 0
        self.realtime = realtime
        self.effects = effects or SensorEffects.off()
        # counts; a dark frame measures it. The fixed pattern belongs to the sensor (``sensor_id``),
        # not to the noise seed: every capture with one camera shares it
        self.black_level = float(self.effects.black_level_counts)
        self.led_timing = led_timing
        self._timeline = led_timeline
        self.line_time_s = float(line_time_s) * binning  # a binned row reads `binning` sensor rows
        self._gain_map, self._dark_map = fixed_pattern(self.effects, (self.height, self.width), sensor_id)
        self._vignetting = vignetting(self.effects, self.model.K, (self.height, self.width))
        hits, front = self.model.intersect_plane(np.zeros(3), np.array([0.0, 0.0, 1.0]))
        flat = hits.reshape(-1, 3)
        row, col, inside = _texel_lookup(sample, flat[:, :2])
        inside &= front.reshape(-1)
        self.pixels = np.flatnonzero(inside)
        n, c = self.pixels.size, rig.num_leds
        if 2 * n * c * 4 > BASIS_BUDGET_BYTES:
            raise LumistageError(f"virtual camera: {n} sample pixels x {c} LEDs do not fit in memory; "
                                 "use a larger binning")
        r, k = row[self.pixels], col[self.pixels]
        self._rho_d = sample.rho_d[r, k].astype(np.float32)  # (n, 3)
        self._rho_s = sample.rho_s[r, k].astype(np.float32)
        rig_t = RigTensors.from_rig(rig, "cpu", torch.float32)
        self._chroma = None
        if rig.has_rgb_power:
            self._chroma = (rig.power_rgb / np.maximum(rig.power, 1e-30)[:, None]).astype(np.float32)
        pos = np.zeros((n, 3))
        pos[:, :2] = flat[self.pixels, :2]
        t = lambda a: torch.as_tensor(np.asarray(a, dtype=np.float32))  # noqa: E731
        self._md = np.empty((n, c), np.float32)
        self._ms = np.empty((n, c), np.float32)
        step = max(1, (1 << 21) // c)
        with torch.no_grad():
            for s in range(0, n, step):
                sl = slice(s, s + step)
                md, ms = lumitexel_terms(rig_t, t(pos[sl]), t(sample.normal[r[sl], k[sl]]),
                                         t(sample.tangent[r[sl], k[sl]]), t(sample.alpha_x[r[sl], k[sl]]),
                                         t(sample.alpha_y[r[sl], k[sl]]))
                self._md[sl] = md.numpy()
                self._ms[sl] = ms.numpy()

    def set_f_number(self, f_number: float) -> None:
        self._transmission = stop_transmission(float(f_number))
        self.f_number = float(f_number)

    @property
    def electrons_per_unit_s(self) -> float:
        """Electrons per second of exposure per lumitexel unit, at the lens' current stop."""
        return self.noise.electrons_per_unit_s * self._transmission

    @property
    def counts_per_unit_s(self) -> float:
        return self.electrons_per_unit_s * FULL_SCALE / self.noise.full_well_e * self.gain

    def radiance(self, led_state: np.ndarray | None = None) -> np.ndarray:
        """Noise-free (H, W, 3) lumitexel-unit radiance under an LED state (the current one by default)."""
        state = np.asarray(self.led_state() if led_state is None else led_state, dtype=np.float32)
        if state.shape != (self.rig.num_leds,):
            raise DeviceError(f"virtual camera: LED state has shape {state.shape}, "
                              f"expected ({self.rig.num_leds},)")
        lit = np.flatnonzero(state)
        # the bases carry the grey E_l; an RGB-power rig (version 2) weights each channel by E_l,ch / E_l
        weights = state[:, None] * self._chroma if self._chroma is not None else state[:, None]
        if lit.size * 4 < state.size:  # one-light-at-a-time and sparse patterns: only lit columns
            d = self._md[:, lit] @ weights[lit]
            s = self._ms[:, lit] @ weights[lit]
        else:
            d = self._md @ weights
            s = self._ms @ weights
        rgb = self._rho_d * d + self._rho_s * s
        img = np.zeros((self.height * self.width, 3), np.float32)
        img[self.pixels] = rgb
        return img.reshape(self.height, self.width, 3)

    def _timed_radiance(self, exposure_s: float) -> np.ndarray:
        """Radiance as this frame saw it: each row's exposure window over the PWM and settle."""
        if self.led_timing is None or self._timeline is None:
            return self.radiance()
        previous, current, changed_at = self._timeline()
        # once settled only the PWM phase matters, and that is drawn per frame: clamping keeps
        # the integrals small numbers (exact) however long ago the pattern changed
        since = min(time.monotonic() - changed_at, self.led_timing.settle_s)
        phase = float(self._rng.uniform(0.0, self.led_timing.period_s))  # drawn either way: same stream
        if since >= self.led_timing.settle_s and is_whole_periods(exposure_s, self.led_timing):
            # every row's window opens after the settle and spans whole periods, so each row saw
            # exactly ``current`` (row_duties' closed form); computing the (rows, LEDs) integrals
            # to find that out was 60 % of a kang2018 OLAT image's capture time
            return self.radiance(current)
        duties = row_duties(np.asarray(previous, np.float64), np.asarray(current, np.float64),
                            since, exposure_s, self.led_timing, phase, self.height, self.line_time_s)
        if np.allclose(duties, current[None], rtol=0, atol=1e-9):
            return self.radiance(current)
        img = np.zeros((self.height * self.width, 3), np.float32)
        row_of = self.pixels // self.width  # pixels are sorted, so each row is one run
        bounds = np.searchsorted(row_of, np.arange(self.height + 1))
        for r in range(self.height):
            sl = slice(bounds[r], bounds[r + 1])
            if sl.start == sl.stop:
                continue
            state = duties[r].astype(np.float32)
            d, sp = self._md[sl] @ state, self._ms[sl] @ state
            img[self.pixels[sl]] = self._rho_d[sl] * d[:, None] + self._rho_s[sl] * sp[:, None]
        return img.reshape(self.height, self.width, 3)

    def capture(self, exposure_s: float) -> np.ndarray:
        if not self.min_exposure_s <= exposure_s <= self.max_exposure_s:
            raise LumistageError(f"exposure {exposure_s:g} s is outside the camera's range "
                                 f"[{self.min_exposure_s:g}, {self.max_exposure_s:g}] s")
        self._frames += 1
        if self._timeout_after is not None and self._frames > self._timeout_after:
            raise DeviceError("virtual camera: timed out waiting for a frame (injected fault)")
        if self.realtime:  # take as long as a real exposure would
            time.sleep(exposure_s)
        radiance = self._timed_radiance(exposure_s) @ self._mix.T.astype(np.float32) * self._true_response
        electrons = np.maximum(radiance, 0) * (exposure_s * self.electrons_per_unit_s)
        fx = self.effects
        if fx.enabled:  # light falls off towards the corners; each pixel converts it at its own gain
            electrons = electrons * (self._vignetting * self._gain_map)
            electrons = electrons + fx.dark_current_e_s * exposure_s * self._dark_map
        if self.noise.enabled:
            electrons = self._rng.poisson(np.minimum(electrons, 1e9)).astype(np.float64)
            electrons += self._rng.normal(0.0, self.noise.read_noise_e, electrons.shape)
        counts = electrons * (FULL_SCALE / self.noise.full_well_e * self.gain) + fx.black_level_counts
        if self.noise.enabled:
            counts = np.round(counts)
        return np.clip(counts, 0, FULL_SCALE).astype(np.float32)

    def describe(self) -> dict[str, Any]:
        return {"kind": self.kind, "width": self.width, "height": self.height, "binning": self.binning,
                "gain": self.gain, "f_number": self.f_number, "counts_per_unit_s": self.counts_per_unit_s,
                "seed": self.seed,
                "noise": vars(self.noise), "sample": self.sample.metadata.get("sample", ""),
                "true_color_matrix": self._mix.tolist(), "true_response": self._true_response,
                "effects": vars(self.effects), "black_level_counts": self.black_level,
                "line_time_s": self.line_time_s,
                "led_timing": None if self.led_timing is None else vars(self.led_timing)}

    def close(self) -> None:
        self._md = self._ms = np.empty((0, 0), np.float32)


class TrackedController:
    """Wraps an LED controller client and remembers what it was told to show.

    A virtual camera photographing a controller in another process (``lumistage
    virtual-rig serve``) cannot read that device's LEDs; it reads ``led_state`` here,
    which follows every upload, show, set_leds and all_off that succeeded.
    """

    def __init__(self, client: Any, num_leds: int) -> None:
        self.client = client
        self._slots: dict[int, np.ndarray] = {}
        self._state = np.zeros(num_leds, np.float64)
        self._previous = self._state.copy()
        self._changed_at = float("-inf")

    def led_state(self) -> np.ndarray:
        return self._state.copy()

    def led_timeline(self) -> tuple[np.ndarray, np.ndarray, float]:
        """(previous state, current state, time.monotonic() of the change), as the host saw it."""
        return self._previous.copy(), self._state.copy(), self._changed_at

    def _set(self, state: np.ndarray) -> None:
        if not np.array_equal(state, self._state):
            self._previous, self._changed_at = self._state, time.monotonic()
        self._state = state

    def __getattr__(self, name: str) -> Any:
        # the rest of the client (device_info, url, checksum, ...) reads, it does not change the
        # LEDs: every command that does is wrapped here
        if name == "client":  # not set yet (copy, unpickling): no recursion
            raise AttributeError(name)
        return getattr(self.client, name)

    def info(self) -> Any:
        return self.client.info()

    def status(self) -> Any:
        return self.client.status()

    def upload_pattern(self, slot: int, values: np.ndarray) -> None:
        self.client.upload_pattern(slot, values)
        self._slots[slot] = np.asarray(values, np.float64) / 255.0

    def upload_and_verify(self, patterns: np.ndarray, progress: Any = None) -> None:
        self.client.upload_and_verify(patterns, progress)
        for k, p in enumerate(np.asarray(patterns)):
            self._slots[k] = p.astype(np.float64) / 255.0

    def show(self, slot: int) -> None:
        self.client.show(slot)
        self._set(self._slots.get(slot, np.zeros_like(self._state)).copy())

    def set_leds(self, indices: Any, values: Any) -> None:
        self.client.set_leds(indices, values)
        state = np.zeros_like(self._state)
        state[np.asarray(indices, int)] = np.asarray(values, np.float64) / 255.0
        self._set(state)

    def all_off(self) -> None:
        self.client.all_off()
        self._set(np.zeros_like(self._state))

    def close(self) -> None:
        self.client.close()
