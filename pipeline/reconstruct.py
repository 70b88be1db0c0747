"""Reconstruction: a capture session to SVBRDF maps (decode with the L-DAE, then fit).

The maps live on a regular texel grid of the sample plane (pipeline.maps.svbrdf). Each texel
takes the fit of the camera pixel its centre projects into (nearest pixel), and only
those pixels are decoded and fitted, at their own plane positions, so the work is
min(#texels, #pixels) whatever the image size. For a virtual session the grid is that of
its ground-truth maps; otherwise the sample region at about one texel per camera pixel.

Per pixel and RGB channel, the # photograph values are decoded into a lumitexel by the
session's model (interface A: decode subtracts the encoded mean itself); an OLAT session
is its own lumitexel (image k = LED k of the OLAT rig, times the OLAT PWM value / 255).
The RGB lumitexels are fitted (interface B). A calibration, when the session names one,
is applied first: colour correction on the measurements, albedo scale on ρd and ρs.

Memory is bounded: the measurements of the needed pixels are gathered image by image
into an array (in RAM when small, else a memory-mapped file in the output folder), then
decoded and fitted chunk by chunk. Every finished chunk is saved atomically under
``OUT/.partial/``, so a cancelled or crashed run resumes where it stopped (docs/reconstruction.md).
Before anything large is allocated the peak is estimated and a job beyond the memory budget
refused (pipeline.memory_budget). One process writes an output folder at a time (a lock
beside it), and the maps are written into a new folder swapped in whole at the end, so the
folder holds the old maps or the new ones, never a mixture (docs/reliability.md).
"""

from __future__ import annotations

import contextlib
import errno
import hashlib
import json
import os
import shutil
import time
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

import numpy as np
import torch

from pipeline.errors import CancelledError, FileFormatError, LumistageError
from pipeline.fileio import (
    atomic_write_json,
    clean_stale_temps,
    fresh_staging,
    load_json_object,
    output_lock,
    recover_folder,
    replace_folder,
    staging_path,
    temp_suffix,
    write_errors_named,
)
from pipeline.fit.refine import DEFAULT_NOISE
from pipeline.maps.svbrdf import SvbrdfMaps, save_maps, texel_centres
from pipeline.memory_budget import check_memory, reconstruct_estimate

STATE_FORMAT = "lumistage-reconstruct-state"
STATE_VERSION = 1
PARTIAL = ".partial"
DEFAULT_CHUNK_PIXELS = 2048
# "luminance": decode each pixel once (the mean of its calibrated R, G, B measurements),
# fit that grey lumitexel, and take the colour from the photographs by NNLS in
# measurement space; "rgb": decode and fit each channel's lumitexel (3 decodes a pixel).
DECODE_MODES = ("luminance", "rgb")
DEFAULT_DECODE = "rgb"
LOST_FRACTION = 0.25  # a texel whose measurements are more than this part unusable is flagged
MIN_USABLE_MEASUREMENTS = 8  # fewer usable than this: the texel's saturated ones are used too
RAM_BUDGET_BYTES = 512 << 20  # measurements larger than this go to a memory-mapped file
_FIT_FIELDS = ("normal", "tangent", "alpha_x", "alpha_y", "rho_d", "rho_s", "residual", "flags")
# per-texel standard deviations (pipeline.fit.confidence), saved with each chunk
_CONF_FIELDS = ("normal_std_deg", "tangent_std_deg", "log_alpha_x_std", "log_alpha_y_std")
_CHUNK_FIELDS = (*_FIT_FIELDS, *_CONF_FIELDS, "confidence_s")  # confidence_s: its seconds per pixel
# what save_maps and save_confidence write (NAME.exr, NAME.png previews, maps.json), and the
# validation of those maps: replaced by a new run; any other entry of the folder (a user's
# notes) is carried over into the new one
MAP_STEMS = ("normal", "tangent", "alpha", "rho_d", "rho_s", "residual", "flags", "mask", "normal_std",
             "tangent_std", "alpha_log_std")
RESULT_FILES = ("confidence.json", "validation.json", "validation.png")
_RESUME_HINT = "then run the same command again: it resumes from the chunks already fitted"


@dataclass(frozen=True)
class ReconstructEvent:
    """Progress: ``done`` of ``total`` pixels fitted, in stage load | fit | write | done."""

    done: int
    total: int
    message: str
    stage: str


@dataclass(frozen=True)
class TexelGrid:
    shape: tuple[int, int]  # (H, W)
    extent_mm: tuple[float, float, float, float]

    def centres(self) -> np.ndarray:
        return texel_centres(self.shape, self.extent_mm)


def refinement_record(noise: float, isotropic_test: bool = True) -> dict[str, Any]:
    """maps.json's ``refinement`` of a refined reconstruction (a batch compares it to skip
    maps made the same way); ``isotropic_test_chi2`` is null when every lobe was fitted
    anisotropic."""
    from pipeline.fit.refine import ISOTROPIC_TEST_CHI2

    return {"in_measurement_space": True, "noise": noise,
            "isotropic_test_chi2": ISOTROPIC_TEST_CHI2 if isotropic_test else None}


def resolve_device(device: str) -> str:
    if device == "auto":
        return "cuda" if torch.cuda.is_available() else "cpu"
    if device.startswith("cuda") and not torch.cuda.is_available():
        raise LumistageError("CUDA was asked for but no CUDA device is available")
    return device


def texel_grid(session: Any, resolution: int | None = None) -> TexelGrid:
    """The ground truth's grid for a virtual session; else the sample region at ``resolution``.

    Without ``resolution`` the texel size is the camera's coarsest pixel footprint over
    the sample (its 99th percentile), so that nearly every texel holds a pixel centre.
    """
    gt_path = session.manifest.get("ground_truth")
    if resolution is None and gt_path:
        doc = load_json_object(session.folder / gt_path / "maps.json")
        w, h = doc["size"]
        return TexelGrid((int(h), int(w)), tuple(float(v) for v in doc["extent_mm"]))  # type: ignore[arg-type]
    region = session.rig().sample_region
    cx, cy = region.center
    sx, sy = region.size
    extent = (cx - sx / 2, cy - sy / 2, cx + sx / 2, cy + sy / 2)
    if resolution is None:
        positions, valid = session.pixel_positions()
        dx = np.linalg.norm(np.diff(positions, axis=1), axis=-1)[valid[:, 1:] & valid[:, :-1]]
        dy = np.linalg.norm(np.diff(positions, axis=0), axis=-1)[valid[1:] & valid[:-1]]
        steps = np.concatenate([dx, dy])
        step = float(np.percentile(steps, 99)) if steps.size else max(sx, sy) / 8
        resolution = max(8, int(np.floor(max(sx, sy) / max(step, 1e-6))))
    if not 1 <= resolution <= 8192:
        raise LumistageError(f"map resolution {resolution} is out of range (1 .. 8192)")
    w = resolution if sx >= sy else max(1, round(resolution * sx / sy))
    h = resolution if sy >= sx else max(1, round(resolution * sy / sx))
    return TexelGrid((h, w), extent)  # type: ignore[arg-type]


def texel_pixels(camera_model: Any, grid: TexelGrid, valid: np.ndarray,
                 positions: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Flat index of the camera pixel that stands for each texel (H, W); -1 where there is none.

    Preferred: among the valid pixels whose plane point (``positions``) falls inside the
    texel, the one closest to its centre, so the fit is of that texel's material. Texels
    no pixel centre falls in (pixels coarser than texels) take the pixel the texel centre
    projects into; with ``positions`` given, the second array returned says which texels
    hold a pixel of their own (the maps' mask).
    """
    h, w = grid.shape
    uv = camera_model.project(grid.centres().reshape(-1, 3))
    col = np.floor(uv[:, 0] + 0.5).astype(np.int64)
    row = np.floor(uv[:, 1] + 0.5).astype(np.int64)
    height, width = valid.shape
    inside = (col >= 0) & (col < width) & (row >= 0) & (row < height)
    idx = np.where(inside, row * width + col, -1)
    ok = inside.copy()
    ok[inside] = valid.reshape(-1)[idx[inside]]
    best = np.where(ok, idx, -1)
    own = ok.copy()
    if positions is not None:
        own[:] = False
        pix = np.flatnonzero(valid.reshape(-1))
        xy = positions.reshape(-1, 3)[pix, :2]
        x0, y0, x1, y1 = grid.extent_mm
        tc = np.floor((xy[:, 0] - x0) / (x1 - x0) * w).astype(np.int64)
        tr = np.floor((y1 - xy[:, 1]) / (y1 - y0) * h).astype(np.int64)
        on = (tc >= 0) & (tc < w) & (tr >= 0) & (tr < h)
        pix, xy, texel = pix[on], xy[on], (tr * w + tc)[on]
        dist = np.linalg.norm(xy - grid.centres().reshape(-1, 3)[texel, :2], axis=-1)
        order = np.lexsort((dist, texel))
        first_texel, first = np.unique(texel[order], return_index=True)
        best[first_texel] = pix[order][first]
        own[first_texel] = True
    return best.reshape(grid.shape), own.reshape(grid.shape)


def _atomic_npz(path: Path, arrays: dict[str, np.ndarray]) -> None:
    tmp = path.with_name(f".{path.stem}{temp_suffix()}.npz")
    try:
        with write_errors_named(path, then=_RESUME_HINT):
            np.savez(tmp, **arrays)
            with open(tmp, "rb+") as fh:
                os.fsync(fh.fileno())
            os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)  # a failed write frees its space at once


def _load_chunk(path: Path, n: int) -> dict[str, np.ndarray] | None:
    """A saved chunk, or None when it is unreadable or the wrong size (then it is redone)."""
    try:
        with np.load(path, allow_pickle=False) as z:
            arrays = {k: z[k] for k in _CHUNK_FIELDS}
    except (OSError, KeyError, ValueError):
        return None
    return arrays if all(a.shape[0] == n for a in arrays.values()) else None


@dataclass
class _Calibration:
    """What reconstruction applies of a calibration (interface E); identity when there is none.

    ``pipeline.calibration.model.Calibration``: corrected RGB = albedo_scale x color_matrix @ RGB
    (applied to the measurements: linear, so it commutes with the encoder and scales ρd, ρs),
    and ``apply_to_rig`` gives the rig with calibrated LED powers and camera centre for the fit.
    """

    color: np.ndarray  # (3, 3), albedo scale included
    cal: Any  # the Calibration, or None
    source: str | None

    @classmethod
    def of(cls, session: Any) -> _Calibration:
        cal = session.calibration()
        if cal is None:
            return cls(np.eye(3), None, None)
        cal.check_rig(session.rig(), session.manifest["calibration"]["path"])
        color = float(cal.albedo_scale) * np.asarray(cal.color_matrix, dtype=np.float64).reshape(3, 3)
        return cls(color, cal, str(session.manifest["calibration"]["path"]))

    def capture_rig(self, rig: Any) -> Any:
        return rig if self.cal is None else self.cal.apply_to_rig(rig)

    def olat_rig(self, capture_rig: Any, olat: Any, device_leds: np.ndarray) -> Any:
        """The OLAT rig with the calibrated powers of its LEDs and the calibrated camera."""
        if self.cal is None:
            return olat
        from pipeline.physics.rig import rig_from_dict

        calibrated = self.cal.apply_to_rig(capture_rig)
        rel = np.ones(capture_rig.num_leds) if self.cal.led_power is None else np.asarray(self.cal.led_power)
        if rel.shape != (capture_rig.num_leds,):
            raise LumistageError(f"{self.source}: calibration has {rel.size} LED powers for "
                                 f"{capture_rig.num_leds} LEDs of rig {capture_rig.name!r}")
        power = olat.power * rel[device_leds]
        src = json.loads(json.dumps(olat.source))
        start = 0
        for board in src["boards"]:
            n = int(board["columns"]) * int(board["rows"])
            board["power"] = power[start:start + n].tolist()
            start += n
        src["camera"] = calibrated.source["camera"]
        return rig_from_dict(src, f"{olat.name} (calibrated)")


MeasurementCalibration = _Calibration  # what validation applies of a calibration, the same way


@dataclass(frozen=True)
class FitSpec:
    """Everything a chunk's decode and fit needs besides its measurements and positions: what a
    distributed run sends each worker once (pipeline.distributed). The model is on the device
    the plan loaded it on; a worker moves it to its own."""

    model: Any  # the LdaeModel (patterns sessions), or None (OLAT)
    fit_rig: Any
    color: np.ndarray  # (3, 3) colour calibration, albedo scale included
    scale: float  # measurement scale (OLAT: 255 / PWM value)
    decode: str
    refine: bool
    noise: float
    isotropic_test: bool = True  # pipeline.fit.refine's model selection (with refine only)

    def to(self, device: str) -> FitSpec:
        """This spec with its model on ``device`` (itself when it is there already)."""
        if self.model is None or str(self.model.device) == str(torch.device(device)):
            return self
        import dataclasses

        return dataclasses.replace(self, model=self.model.to(device))


# one chunk to fit: (chunk index, measurements (n, #, 3) float32, plane positions (n, 3) mm,
# the capture's per-measurement weights (n, #) or None)
ChunkTask = tuple[int, np.ndarray, np.ndarray, np.ndarray | None]


class ChunkRunner(Protocol):
    """Fits chunks and yields (chunk index, fit arrays) as each is done, in any order; the caller
    saves each one. ``device`` names where the work ran (the maps' metadata)."""

    device: str

    def run(self, spec: FitSpec, tasks: Iterable[ChunkTask], cancel: Callable[[], bool] | None
            ) -> Iterator[tuple[int, dict[str, np.ndarray]]]: ...


class LocalRunner:
    """The chunks one after the other in this process."""

    def __init__(self, device: str) -> None:
        self.device = device

    def run(self, spec: FitSpec, tasks: Iterable[ChunkTask], cancel: Callable[[], bool] | None
            ) -> Iterator[tuple[int, dict[str, np.ndarray]]]:
        for index, meas, positions, weights in tasks:
            yield index, fit_chunk(spec, meas, positions, self.device, cancel, weights)


class _Plan:
    """What a session's reconstruction computes: grid, pixels, rigs, decoder, measurement scale."""

    def __init__(self, session: Any, resolution: int | None, device: str, refine: bool = True,
                 noise: float = DEFAULT_NOISE, decode: str = DEFAULT_DECODE,
                 chunk_pixels: int = DEFAULT_CHUNK_PIXELS, saturation_mask: bool = True,
                 isotropic_test: bool = True) -> None:
        if decode not in DECODE_MODES:
            raise LumistageError(f"decode mode must be one of {', '.join(DECODE_MODES)}, got {decode!r}")
        self.session = session
        self.refine = refine
        self.decode = decode
        self.noise = noise
        self.isotropic_test = isotropic_test
        self.kind = session.kind
        self.grid = texel_grid(session, resolution)
        self.calibration = _Calibration.of(session)
        self._load_decoder(session, device)
        # with the model loaded (the available memory then counts it), before the grid's arrays
        check_reconstruct_memory(session, self.grid, resolution, chunk_pixels, self.fit_rig.num_leds)
        positions, valid = session.pixel_positions()
        self.texel_pixel, self.texel_measured = texel_pixels(session.camera_model(), self.grid, valid,
                                                             positions)
        self.pixels = np.unique(self.texel_pixel[self.texel_pixel >= 0])
        if self.pixels.size == 0:
            raise LumistageError(f"{session.folder}: no camera pixel sees the sample region")
        self.positions = positions.reshape(-1, 3)[self.pixels]
        self.num_images = session.num_images
        # the capture's per-measurement weights from its flags (None: every measurement counts)
        self.weights = (np.ones((self.pixels.size, self.num_images), np.float32) if saturation_mask
                        else None)

    def _load_decoder(self, session: Any, device: str) -> None:
        """The model (patterns sessions), the rig to fit with and the measurement scale."""
        capture_rig = session.rig()
        self.model = None
        if self.kind == "patterns":
            from pipeline.ldae.modelio import load_model

            info = session.manifest.get("model") or {}
            if not info.get("path"):
                raise FileFormatError(session.folder / "manifest.json", "model.path",
                                      "is missing: the session does not say which model made its patterns")
            self.model = load_model(session.locate("model"), capture_rig).to(device)
            if info.get("sha256") and info["sha256"] != self.model.sha256:
                raise LumistageError(f"{session.folder}: the session was captured with another version of "
                                     "model "
                                     f"{info['path']} (weights SHA-256 differs)")
            patterns = session.patterns()
            if not np.array_equal(patterns, self.model.patterns_uint8()):
                raise LumistageError(f"{session.folder}: the session's patterns are not those of model "
                                     f"{self.model.path}")
            self.fit_rig = self.calibration.capture_rig(capture_rig)
            self.scale = 1.0
        else:
            leds = np.asarray(session.manifest["olat"]["device_leds"], dtype=np.int64)
            self.fit_rig = self.calibration.olat_rig(capture_rig, session.olat_rig(), leds)
            self.scale = 255.0 / float(session.manifest["olat"]["value"])

    def spec(self) -> FitSpec:
        return FitSpec(self.model, self.fit_rig, self.calibration.color, float(self.scale), self.decode,
                       self.refine, float(self.noise), self.isotropic_test)

    def fingerprint(self) -> str:
        """Identifies the inputs; partial results of another fingerprint are discarded."""
        h = hashlib.sha256()
        h.update((self.session.folder / "manifest.json").read_bytes())
        h.update(self.pixels.tobytes())
        h.update(np.asarray(self.grid.extent_mm).tobytes())
        h.update(self.calibration.color.tobytes())
        if self.weights is None:  # (masked runs keep the fingerprint they always had)
            h.update(b"no-saturation-mask")
        if self.model is not None:
            h.update(self.model.sha256.encode())
            # "restarts": chunks refined before the grid restarts existed are not resumed into these;
            # "isotropic-test": nor those refined without the isotropy test into runs with it
            test = " isotropic-test" if self.isotropic_test else ""
            h.update(f"refine {self.noise!r} restarts{test}".encode() if self.refine else b"decoded-only")
            if self.decode != "rgb":  # (rgb runs keep the fingerprint they always had)
                h.update(f"decode {self.decode}".encode())
        return h.hexdigest()


def check_reconstruct_memory(session: Any, grid: TexelGrid, resolution: int | None, chunk_pixels: int,
                             leds: int) -> None:
    """Refuse a reconstruction whose estimated peak exceeds the memory budget, naming the
    option that makes it large (--resolution or --chunk); ``leds``: of the rig fitted with."""
    h, w = grid.shape
    cw, ch = session.image_size()
    est = reconstruct_estimate(h * w, cw * ch, session.num_images, leds, chunk_pixels, RAM_BUDGET_BYTES)
    if est.chunk > est.texels:
        what = (f"reconstruction with --chunk {chunk_pixels} (up to {min(chunk_pixels, h * w, cw * ch):,} "
                f"pixels x {leds:,} LEDs at a time)")
        advice = "use a smaller --chunk"
    else:
        source = f"--resolution {resolution}" if resolution is not None else "the session's grid"
        what = f"reconstruction of {w:,} x {h:,} texels ({source})"
        advice = "use a lower --resolution"
    check_memory(est.total, what, advice)


def _memory_mapped(path: Path, shape: tuple[int, ...]) -> np.ndarray:
    """A float32 .npy memory map whose blocks are allocated now: a full disk fails here, naming
    the file, and not as a bus error when a page is first written."""
    with write_errors_named(path, then=_RESUME_HINT):
        meas = np.lib.format.open_memmap(path, mode="w+", dtype=np.float32, shape=shape)
        if hasattr(os, "posix_fallocate"):
            with open(path, "rb+") as fh:
                try:
                    os.posix_fallocate(fh.fileno(), 0, os.fstat(fh.fileno()).st_size)
                except OSError as exc:
                    if exc.errno not in (errno.EOPNOTSUPP, errno.EINVAL, errno.ENOSYS):
                        raise
    return meas


def _gather_measurements(plan: _Plan, partial: Path, cancel: Callable[[], bool] | None
                         ) -> Iterator[tuple[int, np.ndarray | None]]:
    """Yield (images read, None) while reading, then (total, array (P, #, 3) float32)."""
    p, k = plan.pixels.size, plan.num_images
    nbytes = p * k * 3 * 4
    if nbytes <= RAM_BUDGET_BYTES:
        meas = np.empty((p, k, 3), np.float32)
    else:
        meas = _memory_mapped(partial / "measurements.npy", (p, k, 3))
    for i in range(k):
        if cancel is not None and cancel():
            raise CancelledError("reconstruction cancelled")
        img = plan.session.image(i).reshape(-1, 3)
        meas[:, i, :] = img[plan.pixels]
        if plan.weights is not None:
            plan.weights[:, i] = measurement_weights(plan.session.flags(i).reshape(-1, 3)[plan.pixels])
        yield i + 1, None
    yield k, meas


def measurement_weights(flags: np.ndarray) -> np.ndarray:
    """Weight (P,) of each pixel's measurement from its capture flags (P, 3).

    Saturated in any channel: 0 (the value is only a lower bound). Below the noise floor: 0.5
    (unbiased once the dark frame is out, but its error is read and dark noise, larger than
    the relative shot noise the refinement's stopping rule assumes)."""
    from pipeline.acquisition.hdr import DARK, SATURATED

    f = np.bitwise_or.reduce(flags.astype(np.uint8), axis=-1)
    return np.where(f & SATURATED, 0.0, np.where(f & DARK, 0.5, 1.0)).astype(np.float32)


def _calibrated(spec: FitSpec, meas: np.ndarray, device: str) -> torch.Tensor:
    """Photograph values of a chunk (n, #, 3) with the colour calibration applied: (n, 3, #)."""
    m = torch.as_tensor(np.asarray(meas, dtype=np.float32), device=device)
    color = torch.as_tensor(spec.color, dtype=torch.float32, device=device)
    return torch.einsum("ij,nkj->nik", color, m).contiguous()


def _lumitexels(plan: FitSpec, calibrated: torch.Tensor) -> torch.Tensor:
    """Calibrated measurements (n, 3, #) to lumitexels: RGB (n, 3, c), or grey (n, c) when
    the plan decodes luminance."""
    n, _, k = calibrated.shape
    if plan.model is None:
        return calibrated * plan.scale
    if plan.decode == "luminance":
        return plan.model.decode(calibrated.mean(dim=1))
    decoded = plan.model.decode(calibrated.reshape(n * 3, k))
    return decoded.reshape(n, 3, -1)


def fit_chunk(spec: FitSpec, meas: np.ndarray, positions: np.ndarray, device: str,
              cancel: Callable[[], bool] | None = None, weights: np.ndarray | None = None
              ) -> dict[str, np.ndarray]:
    """One chunk's arrays (what is saved under ``.partial/``, _CHUNK_FIELDS); a pure function of
    its inputs. ``weights``: the capture's per-measurement weights (n, #), or None."""
    return _fit_chunk(spec.to(device), meas, positions, device, cancel, weights)


def _fit_chunk(plan: FitSpec, meas: np.ndarray, positions: np.ndarray, device: str,
               cancel: Callable[[], bool] | None, weights: np.ndarray | None = None,
               stage_seconds: dict[str, float] | None = None) -> dict[str, np.ndarray]:
    """Decode (or take the OLAT lumitexels), fit, refine against the measurements (saturated ones
    left out by ``weights``), and the fit's per-point uncertainty. ``stage_seconds``: filled with
    the wall seconds of each stage (decode, geometry, fit, refine, confidence; the benchmark's)."""
    clock = [time.perf_counter()]

    def stage(name: str) -> None:
        now = time.perf_counter()
        if stage_seconds is not None:
            stage_seconds[name] = stage_seconds.get(name, 0.0) + now - clock[0]
        clock[0] = now

    from pipeline.fit import fit_lumitexels
    from pipeline.fit.flags import FitFlags
    from pipeline.fit.lm import LmSettings
    from pipeline.fit.model import point_geometry
    from pipeline.fit.refine import refine_with_measurements
    from pipeline.physics.lumitexel import RigTensors

    calibrated = _calibrated(plan, meas, device)
    lum = _lumitexels(plan, calibrated)
    stage("decode")
    lost = None
    if weights is not None:
        lost = np.mean(weights < 1, axis=1) > LOST_FRACTION
        # a texel left with fewer usable measurements than a fit needs keeps them all (flagged):
        # clipped values still bound the fit where nothing else does, none would leave it free
        starved = np.count_nonzero(weights > 0, axis=1) < min(MIN_USABLE_MEASUREMENTS, weights.shape[1])
        weights = np.where(starved[:, None], np.float32(1), weights)
    olat_weights = weights if plan.model is None else None  # an OLAT lumitexel is its measurements
    # the chunk's geometry against every LED, once: the fit, the refinement and the confidence
    # all take it (each computed its own, 11 % of a kang2018 chunk)
    geo = point_geometry(RigTensors.from_rig(plan.fit_rig, device, torch.float32),
                         torch.as_tensor(np.asarray(positions, np.float32), device=device))
    stage("geometry")
    # (fine_lm=False, the refinement continuing from the coarse LEDs' fit, was 1.3x faster but
    # cost 0.45 dB on the kang2018 brushed-metal demo: docs/fitting.md, "Coarse to fine")
    fit = fit_lumitexels(plan.fit_rig, lum, positions, device=device, cancel=cancel, weights=olat_weights,
                         geometry=geo)
    if lost is not None:
        fit.flags[lost] |= np.uint32(FitFlags.MEASUREMENTS_LOST)
    stage("fit")
    if plan.model is not None and (plan.refine or plan.decode != "rgb"):
        # the refinement; for a luminance decode without it, only its colour NNLS against the
        # photographs (no LM iteration), which gives the grey fit its RGB albedos
        settings = None if plan.refine else LmSettings(max_iterations=0)
        fit = refine_with_measurements(plan.fit_rig, fit, calibrated, plan.model.patterns_quantized(),
                                       positions, device=device, noise=plan.noise if plan.refine else 0.0,
                                       settings=settings, cancel=cancel, weights=weights, geometry=geo,
                                       isotropic_test=plan.refine and plan.isotropic_test)
    arrays = _albedos_in_range({k: np.asarray(getattr(fit, k)) for k in _FIT_FIELDS})
    stage("refine")
    t = time.perf_counter()
    arrays.update(_confidence(plan, fit, calibrated, positions, device, geo))
    del geo
    stage("confidence")
    # the uncertainty's cost, shared over the chunk's pixels: sums right wherever chunks ran
    arrays["confidence_s"] = np.full(len(positions), (time.perf_counter() - t) / max(1, len(positions)))
    return arrays


def _albedos_in_range(arrays: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """Albedos a maps folder cannot hold, clamped and flagged: a texel whose measurements hold no
    light of the LEDs can fit without bound, and one such texel must not lose the whole result."""
    from pipeline.fit.flags import FitFlags
    from pipeline.maps.svbrdf import ALBEDO_MAX

    clamped = np.zeros(arrays["flags"].shape, bool)
    for name in ("rho_d", "rho_s"):
        v = arrays[name]
        clamped |= ~np.all(np.isfinite(v) & (v >= 0) & (v <= ALBEDO_MAX), axis=-1)
        arrays[name] = np.clip(np.nan_to_num(v, nan=0.0, posinf=ALBEDO_MAX, neginf=0.0), 0.0, ALBEDO_MAX)
    arrays["flags"] = np.where(clamped, arrays["flags"] | np.uint32(FitFlags.ALBEDO_CLAMPED), arrays["flags"])
    return arrays


def _confidence(plan: FitSpec, fit: Any, calibrated: torch.Tensor, positions: np.ndarray, device: str,
                geometry: Any = None) -> dict[str, np.ndarray]:
    """Uncertainty of each point's fit given the photographs (pipeline.fit.confidence): in the
    space of the measurements themselves, the patterns' values (OLAT: the lumitexel)."""
    from pipeline.fit.confidence import parameter_uncertainty

    if plan.model is None:
        values = parameter_uncertainty(plan.fit_rig, fit, calibrated * plan.scale, positions, None,
                                       plan.noise, device, geometry)
    else:
        values = parameter_uncertainty(plan.fit_rig, fit, calibrated, positions,
                                       plan.model.patterns_quantized(), plan.noise, device, geometry)
    return values


def reconstruct_steps(
    session_folder: str | Path,
    out_folder: str | Path,
    device: str = "cpu",
    chunk_pixels: int = DEFAULT_CHUNK_PIXELS,
    cancel: Callable[[], bool] | None = None,
    resume: bool = True,
    resolution: int | None = None,
    refine: bool = True,
    noise: float = DEFAULT_NOISE,
    decode: str = DEFAULT_DECODE,
    saturation_mask: bool = True,
    runner: ChunkRunner | None = None,
    isotropic_test: bool = True,
) -> Iterator[ReconstructEvent]:
    """The reconstruction as a generator of progress events (a studio worker drives it).

    ``refine``: after fitting the decoded lumitexels, refine each fit against the
    photographs themselves until its residual reaches ``noise`` (pipeline.fit.refine);
    OLAT sessions are fitted directly either way. ``decode``: one of DECODE_MODES.
    ``saturation_mask``: leave saturated measurements out of the fit and refinement and
    down-weight those below the noise floor (the capture's flags); texels that lose more
    than LOST_FRACTION are flagged MEASUREMENTS_LOST. ``isotropic_test``: the refinement keeps an
    isotropic lobe wherever the anisotropic one is not significantly better (pipeline.fit.refine);
    False fits every lobe anisotropic.
    ``runner``: where the chunks are fitted (default: here, one after the other on ``device``;
    pipeline.distributed.DaskRunner: on a Dask cluster). This process reads the session and
    writes every chunk and the maps either way.
    """
    from pipeline.acquisition.session import Session

    t0 = time.perf_counter()
    device = resolve_device(device)
    session = Session.open(session_folder)
    if session.missing():
        raise LumistageError(f"{session.folder}: session is incomplete ({len(session.missing())} of "
                             f"{session.num_images} images missing); finish it with "
                             "lumistage capture --resume")
    if chunk_pixels < 1:
        raise LumistageError(f"chunk size must be >= 1 pixel, got {chunk_pixels}")
    out = Path(out_folder)
    if out.resolve() == Path(session.folder).resolve():
        raise LumistageError(f"{out}: the maps folder must not be the session folder")
    if not 0.0 <= noise < 1.0:
        raise LumistageError(f"measurement noise must be in [0, 1), got {noise}")
    plan = _Plan(session, resolution, device, refine, noise, decode, chunk_pixels, saturation_mask,
                 isotropic_test)
    out = out.resolve()  # the real folder is swapped, not a symbolic link to it
    with output_lock(out, "reconstruction"):
        _prepare_out(out)
        yield from _reconstruct_locked(plan, out, runner or LocalRunner(device), chunk_pixels, cancel,
                                       resume, t0)


def _is_carried_over(name: str) -> bool:
    """Whether an entry of a maps folder is not part of the maps (so a new run keeps it)."""
    p = Path(name)
    return not (name.startswith(".") or name == "maps.json" or name in RESULT_FILES
                or (p.suffix in (".exr", ".png") and p.stem in MAP_STEMS))


def _prepare_out(out: Path) -> None:
    """Check and tidy the output folder (holding its lock): it must be a maps folder, an
    interrupted one or a new one; what killed runs left is put back or removed."""
    if out.exists() and not out.is_dir():
        raise LumistageError(f"{out}: exists and is not a folder; give --out a folder for the maps")
    with write_errors_named(out, then=_RESUME_HINT):
        recover_folder(out, _is_carried_over)
        if out.is_dir() and not ((out / "maps.json").exists() or (out / PARTIAL).exists()):
            foreign = sorted(n for n in os.listdir(out) if _is_carried_over(n))
            if foreign:
                raise LumistageError(f"{out}: is not a maps folder (it holds {foreign[0]!r} and no "
                                     "maps.json); give --out a new or empty folder")
        clean_stale_temps(out)
        clean_stale_temps(out / PARTIAL)


def _open_partial(out: Path, state: dict[str, Any], resume: bool) -> Path:
    """``OUT/.partial`` with ``state``: kept when it holds the same inputs (resume), else new."""
    partial = out / PARTIAL
    with write_errors_named(partial / "state.json", then=_RESUME_HINT):
        if partial.exists():
            old = None
            with contextlib.suppress(LumistageError):
                old = load_json_object(partial / "state.json")
            if not resume or old != state:
                shutil.rmtree(partial)
        partial.mkdir(parents=True, exist_ok=True)
        atomic_write_json(partial / "state.json", state)
    return partial


def _reconstruct_locked(plan: _Plan, out: Path, runner: ChunkRunner, chunk_pixels: int,
                        cancel: Callable[[], bool] | None, resume: bool, t0: float
                        ) -> Iterator[ReconstructEvent]:
    state = {"format": STATE_FORMAT, "version": STATE_VERSION, "fingerprint": plan.fingerprint(),
             "chunk_pixels": int(chunk_pixels), "pixels": int(plan.pixels.size)}
    partial = _open_partial(out, state, resume)
    total = int(plan.pixels.size)
    starts = list(range(0, total, chunk_pixels))
    chunk_files = [partial / f"chunk_{i:05d}.npz" for i in range(len(starts))]
    results: list[dict[str, np.ndarray] | None] = [
        _load_chunk(f, min(total, s + chunk_pixels) - s) if f.exists() else None
        for f, s in zip(chunk_files, starts, strict=True)]
    done = sum(min(total, s + chunk_pixels) - s
               for s, r in zip(starts, results, strict=True) if r is not None)
    if done:
        yield ReconstructEvent(done, total, f"resuming: {done} of {total} pixels already fitted", "fit")
    meas = None
    if done < total:
        for read, arr in _gather_measurements(plan, partial, cancel):
            if arr is None:
                if read % 16 == 0 or read == plan.num_images:
                    yield ReconstructEvent(done, total, f"reading image {read}/{plan.num_images}", "load")
            else:
                meas = arr
    def tasks(meas: np.ndarray | None) -> Iterator[ChunkTask]:
        """The chunks not saved yet, each sliced (and copied off a memory map) when asked for."""
        for i, start in enumerate(starts):
            if results[i] is None:
                if cancel is not None and cancel():
                    raise CancelledError("reconstruction cancelled")
                assert meas is not None
                sl = slice(start, min(total, start + chunk_pixels))
                weights = None if plan.weights is None else plan.weights[sl]
                yield i, np.ascontiguousarray(meas[sl]), plan.positions[sl], weights

    for i, arrays in runner.run(plan.spec(), tasks(meas), cancel):
        n = min(total, starts[i] + chunk_pixels) - starts[i]
        if results[i] is not None or any(a.shape[0] != n for a in arrays.values()):
            raise LumistageError(f"chunk {i} came back twice or with the wrong size (runner {runner.device})")
        _atomic_npz(chunk_files[i], arrays)
        results[i] = arrays
        done += n
        rate = done / max(time.perf_counter() - t0, 1e-9)
        yield ReconstructEvent(done, total, f"fitted {done}/{total} pixels ({rate:.0f} px/s)", "fit")
    if cancel is not None and cancel():
        raise CancelledError("reconstruction cancelled")
    if any(r is None for r in results):
        raise LumistageError(f"{out}: {sum(r is None for r in results)} chunks were not fitted "
                             f"(runner {runner.device}); {_RESUME_HINT}")
    del meas
    yield ReconstructEvent(total, total, "writing maps", "write")
    fits = {k: np.concatenate([r[k] for r in results if r is not None]) for k in _CHUNK_FIELDS}
    maps = _assemble(plan, fits, time.perf_counter() - t0, runner.device)
    _write_maps(maps, out, _assemble_confidence(plan, fits, maps))
    yield ReconstructEvent(total, total, f"wrote {out}", "done")


def _write_maps(maps: SvbrdfMaps, out: Path, confidence: Any = None) -> None:
    """Write the maps into a new folder beside ``out`` and swap it in whole: until the swap
    ``out`` keeps the old maps (and ``.partial``, for a resume), after it the new ones."""
    from pipeline.maps.confidence import save_confidence

    staged = staging_path(out)
    try:
        with write_errors_named(out, {staged: out}, then=_RESUME_HINT):
            fresh_staging(out)
            save_maps(maps, staged)
            if confidence is not None:
                save_confidence(confidence, staged)
            replace_folder(staged, out, _is_carried_over)  # the old folder and its .partial go
    except BaseException:
        shutil.rmtree(staged, ignore_errors=True)  # frees the space a full disk needs
        raise


def _texel_values(plan: _Plan, values: np.ndarray, default: Any) -> np.ndarray:
    """Per-pixel values (P, ...) on the texel grid (nearest pixel); ``default`` where none."""
    h, w = plan.grid.shape
    tp = plan.texel_pixel.reshape(-1)
    mask = tp >= 0
    slot = np.searchsorted(plan.pixels, np.where(mask, tp, plan.pixels[0]))
    vals = values[slot]
    vals[~mask] = default
    return vals.reshape(h, w, *vals.shape[1:])


def _assemble_confidence(plan: _Plan, fits: dict[str, np.ndarray], maps: SvbrdfMaps) -> Any:
    """The confidence maps (pipeline.maps.confidence) on the maps' grid; unmeasured texels capped."""
    from pipeline.fit.confidence import ANGLE_CAP_DEG, LOG_ALPHA_CAP, summary
    from pipeline.maps.confidence import ConfidenceMaps

    caps = {"normal_std_deg": ANGLE_CAP_DEG, "tangent_std_deg": ANGLE_CAP_DEG,
            "log_alpha_x_std": LOG_ALPHA_CAP, "log_alpha_y_std": LOG_ALPHA_CAP}
    planes = {}
    for name, cap in caps.items():
        plane = _texel_values(plan, fits[name], cap).astype(np.float32)
        if maps.mask is not None:
            plane[~maps.mask] = cap
        planes[name] = plane
    meta = {
        "method": "linearised covariance sigma^2 (J^T J)^-1 of the fit at its solution, J the Jacobian of "
                  "the measurements (the patterns' values; OLAT: the lumitexel) with respect to the frame's "
                  "rotations, ln alpha_x, ln alpha_y, rho_d, rho_s (grey); sigma^2 the larger of "
                  "(noise |y|)^2 / k and |r|^2 / (k - 7) (docs/reconstruction.md)",
        "noise": plan.noise,
        "caps": {"angle_deg": ANGLE_CAP_DEG, "log_alpha": LOG_ALPHA_CAP},
        "medians_over_mask": {k: round(v, 5) for k, v in summary(planes, maps.mask).items()},
        "seconds": round(float(fits["confidence_s"].sum()), 3),
    }
    return ConfidenceMaps(planes["normal_std_deg"], planes["tangent_std_deg"], planes["log_alpha_x_std"],
                          planes["log_alpha_y_std"], meta)


def _assemble(plan: _Plan, fits: dict[str, np.ndarray], seconds: float, device: str) -> SvbrdfMaps:
    """Texel maps from the per-pixel fits (nearest pixel); texels with no pixel are masked."""
    h, w = plan.grid.shape
    tp = plan.texel_pixel.reshape(-1)
    mask = tp >= 0
    slot = np.searchsorted(plan.pixels, np.where(mask, tp, plan.pixels[0]))

    def take(name: str, default: np.ndarray) -> np.ndarray:
        vals = fits[name][slot]
        vals[~mask] = default
        return vals.reshape(h, w, *vals.shape[1:])

    info = plan.session.manifest
    return SvbrdfMaps(
        normal=take("normal", np.array([0.0, 0.0, 1.0])).astype(np.float32),
        tangent=take("tangent", np.array([1.0, 0.0, 0.0])).astype(np.float32),
        alpha_x=take("alpha_x", np.array(0.1)).astype(np.float32),
        alpha_y=take("alpha_y", np.array(0.1)).astype(np.float32),
        rho_d=take("rho_d", np.zeros(3)).astype(np.float32),
        rho_s=take("rho_s", np.zeros(3)).astype(np.float32),
        extent_mm=plan.grid.extent_mm,
        residual=take("residual", np.array(0.0)).astype(np.float32),
        flags=take("flags", np.array(0)).astype(np.uint32),
        mask=(mask & plan.texel_measured.reshape(-1)).reshape(h, w),
        metadata={
            "source": "lumistage reconstruct",
            "session": str(Path(plan.session.folder).resolve()),
            "session_kind": plan.kind,
            "rig": {"name": info["rig"]["name"], "hash": info["rig"]["hash"]},
            "fit_rig": plan.fit_rig.name,
            "model": None if plan.model is None else {"path": str(plan.model.path),
                                                      "sha256": plan.model.sha256},
            "calibration": plan.calibration.source,
            "refinement": (refinement_record(plan.noise, plan.isotropic_test)
                           if plan.model is not None and plan.refine else None),
            "decode": None if plan.model is None else plan.decode,
            "pixels_fitted": int(plan.pixels.size),
            "texel_to_pixel": "the pixel inside the texel closest to its centre, else the pixel the "
                              "centre projects into (then mask = 0)",
            "seconds": round(seconds, 3),
            "device": device,
        },
    )


def reconstruct_session(
    session_folder: str | Path,
    out_folder: str | Path,
    device: str = "cpu",
    chunk_pixels: int = DEFAULT_CHUNK_PIXELS,
    progress: Callable[[int, int], None] | None = None,
    cancel: Callable[[], bool] | None = None,
    resume: bool = True,
    resolution: int | None = None,
    refine: bool = True,
    noise: float = DEFAULT_NOISE,
    decode: str = DEFAULT_DECODE,
    saturation_mask: bool = True,
    runner: ChunkRunner | None = None,
    isotropic_test: bool = True,
) -> Path:
    """Interface G: reconstruct a session into a maps folder and return its path."""
    steps = reconstruct_steps(session_folder, out_folder, device, chunk_pixels, cancel, resume, resolution,
                              refine, noise, decode, saturation_mask, runner, isotropic_test)
    for event in steps:
        if progress is not None:
            progress(event.done, event.total)
    return Path(out_folder)
