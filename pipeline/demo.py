"""The end-to-end demo: virtual capture, reconstruction, OLAT ground truth, relit comparison.

On the virtual rig (virtual LED controller + virtual camera, the real protocol and file
formats): capture a built-in sample under the shipped model's patterns, reconstruct it;
capture the same sample one LED at a time and fit that (the OLAT fit, the best any
fitting of this rig can do); render the ground-truth maps, the reconstruction and the
OLAT fit under novel lights and a novel view, and score them (pipeline.maps.metrics).
Choices and measured figures: docs/demo.md.
"""

from __future__ import annotations

import json
import os
import time
from collections.abc import Callable, Iterator
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from pipeline.errors import CancelledError, LumistageError
from pipeline.maps.render import DiskLight, Light, PointLight, render_maps
from pipeline.maps.svbrdf import SvbrdfMaps, load_maps

REPORT_FORMAT = "lumistage-demo-report"
REPORT_VERSION = 1
DEFAULT_SAMPLE = "brushed-metal"
DEFAULT_MODEL = "mini-16"
DEFAULT_RESOLUTION = 48  # texels per side of the 120 mm sample: 2.5 mm, coarser than any binned pixel
DEFAULT_BINNING = 2
NOVEL_VIEW = (70.0, -150.0, 180.0)  # not the camera (0, -200, 200): 20 deg around, 5 deg higher
DIFF_RANGE = 0.25  # |display difference| mapped to the full colour scale of the difference images
VALIDATION_LIGHTS = 8  # held-out validation photographs of the demo's session (docs/validation.md)


@dataclass(frozen=True)
class DemoRig:
    """A rig the demo runs on: its shipped model, the OLAT ground-truth rig (a subset of its
    LEDs, or all of them) and the camera binning that keeps the demo within minutes."""

    rig: str
    model: str
    olat_rig: str | None  # None: every LED of ``rig``
    binning: int


DEMO_RIGS = {
    "mini": DemoRig("mini", DEFAULT_MODEL, None, DEFAULT_BINNING),  # 128 x 102 px, 640 OLAT images
    # the paper's rig: 2,736 x 2,192 px binned 20 -> 136 x 109; OLAT over kang2018-gt's 2,560 LEDs
    "kang2018": DemoRig("kang2018", "kang2018-32", "kang2018-gt", 20),
}


@dataclass(frozen=True)
class DemoRender:
    name: str
    light: Light
    view: tuple[float, float, float]

    def describe(self) -> dict[str, Any]:
        lt = self.light
        if isinstance(lt, PointLight):
            light = {"type": "point", "position": list(lt.position), "power": float(lt.points().powers[0])}
        else:
            light = {"type": "disk", "center": list(lt.center), "radius_mm": lt.radius,
                     "power": float(lt.points().powers.sum()), "normal": lt.resolved_normal().tolist()}
        return {"name": self.name, "light": light, "view": list(self.view)}


NOVEL_RENDERS = (
    DemoRender("point-front-right", PointLight((60.0, -50.0, 150.0)), NOVEL_VIEW),
    DemoRender("point-back-left-low", PointLight((-90.0, 70.0, 90.0)), NOVEL_VIEW),
    DemoRender("disk-40mm-left", DiskLight((-70.0, -30.0, 160.0), 40.0), NOVEL_VIEW),
    DemoRender("disk-25mm-back", DiskLight((20.0, 90.0, 130.0), 25.0), NOVEL_VIEW),
)


@dataclass(frozen=True)
class SensorSetup:
    """The virtual sensor's effects and the capture's corrections (docs/demo.md, "Sensor effects").

    On by default: a realistic sensor (black level, dark current, fixed-pattern noise,
    vignetting) with dark frames, a flat field from the diffuse patch, the saturation mask
    and per-pattern metering. The switches let the demo show what each correction buys."""

    sensor_effects: bool = True
    dark_frames: bool = True
    flat_field: bool = True
    saturation_mask: bool = True
    meter: str = "per-pattern"
    max_frames: int | None = None  # bracket frames per image (None: the capture's default)
    pwm_sync: bool = True
    settle: bool = True

    def effects(self) -> Any:
        from pipeline.acquisition.sensor_model import SensorEffects

        return SensorEffects() if self.sensor_effects else SensorEffects.off()

    def options(self, flat: np.ndarray | None = None) -> Any:
        from pipeline.acquisition.capture import CaptureOptions

        return CaptureOptions(pwm_sync=self.pwm_sync, settle=self.settle, dark_frames=self.dark_frames,
                              flat_field=flat, meter=self.meter, max_frames=self.max_frames)


FLAT_FIELD_IMAGES = 16  # photographs of the diffuse patch averaged into the flat field (0.3 % noise)
# The flat field's uniform patterns give the sample centre at most this diffuse irradiance
# (lumitexel units per unit albedo): mini's every LED at 255, which the virtual camera takes
# unsaturated at its shortest exposure. kang2018's 10,240 LEDs at 255 give 3,317 and saturate
# every pixel even at 0.25 ms (the flat field then had no pixel to fit), so they light at 16.
FLAT_FIELD_IRRADIANCE = 210.4


def flat_field_level(rig: Any) -> int:
    """The PWM level (1..255) of every LED in the flat field's photographs of ``rig``."""
    from pipeline.calibration.radiometric import diffuse_basis

    full = float(diffuse_basis(rig, np.zeros((1, 3))).sum())
    return int(np.clip(np.floor(255 * FLAT_FIELD_IRRADIANCE / max(full, 1e-12)), 1, 255))


@dataclass(frozen=True)
class DemoEvent:
    stage: str  # capture | olat-capture | reconstruct | olat-fit | render | validate | done
    done: int
    total: int
    message: str


def _atomic_json(path: Path, doc: dict[str, Any]) -> None:
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    tmp.write_text(json.dumps(doc, indent=2) + "\n", encoding="utf-8")
    os.replace(tmp, path)


def capture_virtual(folder: Path, rig: Any, sample: SvbrdfMaps, *, olat: bool, model: str, binning: int,
                    seed: int, cancel: Callable[[], bool] | None, stage: str, olat_rig: Any = None,
                    validation: int = 0, sensor: SensorSetup | None = None, flat: np.ndarray | None = None,
                    patterns: np.ndarray | None = None, true_rig: Any = None) -> Iterator[DemoEvent]:
    """One virtual capture into ``folder`` (resumed if a previous run left it unfinished).

    ``rig`` is the rig the session records (what reconstruction believes); ``true_rig`` (default
    ``rig``) the one the virtual controller and camera light and render with.
    ``validation``: held-out photographs to add; ``patterns``: capture these (uint8) instead of
    the model's (the flat-field session)."""
    from pipeline.acquisition.capture import CaptureToken, run_capture
    from pipeline.acquisition.geometry import PinholeCamera
    from pipeline.acquisition.session import MANIFEST, Session
    from pipeline.acquisition.setup import CameraSpec, model_patterns, open_capture_rig

    sensor = sensor or SensorSetup()
    resuming = (folder / MANIFEST).exists()
    crig = open_capture_rig(true_rig or rig, "virtual", CameraSpec("virtual"), binning=binning, seed=seed,
                            sample_maps=sample, effects=sensor.effects())
    try:
        cam = crig.camera
        if resuming:
            session = Session.open(folder)
        else:
            common = {"rig": rig, "camera": cam.describe(), "ground_truth": sample,
                      "camera_model": PinholeCamera.from_rig(rig.camera).resized(cam.width, cam.height)}
            if olat:
                session = Session.create(folder, kind="olat", olat_rig=olat_rig or rig, **common)
            elif patterns is not None:
                session = Session.create(folder, kind="patterns", patterns=patterns,
                                         model={"name": "uniform patterns (flat field)"}, **common)
            else:
                patterns, info = model_patterns(model, rig)
                session = Session.create(folder, kind="patterns", patterns=patterns, model=info, **common)
        token = CaptureToken()
        lights = None
        if validation:
            from pipeline.acquisition.validation_lights import choose_validation_lights

            lights = choose_validation_lights(rig, validation, seed)
        for ev in run_capture(session, cam, crig.controller, token=token, validation=lights,
                              options=sensor.options(flat)):
            if cancel is not None and cancel():
                token.cancel()
            yield DemoEvent(stage, ev.done, ev.total, ev.message)
    finally:
        crig.close()


def snapshot_model(name_or_path: str, dest: Path, attempts: int = 3) -> Path:
    """Copy a model folder to ``dest`` (once) so a run is immune to the model being retrained.

    The copy is verified by loading it (the sidecar's weights hash); a copy caught between the
    writer's two atomic renames fails that check and is taken again.
    """
    import shutil

    from pipeline.ldae.modelio import load_model, resolve_model_path

    if (dest / "model.json").exists():
        load_model(dest)
        return dest
    src = resolve_model_path(name_or_path)
    for attempt in range(attempts):
        tmp = dest.with_name(f".{dest.name}.{os.getpid()}.tmp")
        shutil.rmtree(tmp, ignore_errors=True)
        shutil.copytree(src, tmp)
        try:
            load_model(tmp)
        except LumistageError:
            shutil.rmtree(tmp, ignore_errors=True)
            if attempt == attempts - 1:
                raise
            time.sleep(1.0)
            continue
        os.replace(tmp, dest)
        return dest
    raise LumistageError(f"{src}: could not copy the model")  # pragma: no cover


def _common_mask(*maps: SvbrdfMaps) -> np.ndarray:
    m = np.ones(maps[0].shape, bool)
    for mp in maps:
        if mp.mask is not None:
            m &= mp.mask
    return m


# a texel whose specular albedo (grey) is at least this has a lobe the photographs show; below
# it (brushed-metal's dark surround: ρs 0.05 at α 0.3) the roughness barely changes a pixel
VISIBLE_LOBE_RHO_S = 0.2


def parameter_errors(gt: SvbrdfMaps, fit: SvbrdfMaps, mask: np.ndarray) -> dict[str, float]:
    """Per-texel errors of fitted maps against the ground truth, over ``mask``.

    Roughness is compared as the sorted pair (larger, smaller α), since a fit reports
    αx >= αy with the tangent along αx while ground truth may use either order; also over
    the texels with a visible lobe alone (ground-truth grey ρs >= VISIBLE_LOBE_RHO_S).
    """
    n_gt = gt.normal / np.linalg.norm(gt.normal, axis=-1, keepdims=True)
    n_fit = fit.normal / np.linalg.norm(fit.normal, axis=-1, keepdims=True)
    ang = np.degrees(np.arccos(np.clip(np.sum(n_gt * n_fit, -1), -1.0, 1.0)))[mask]
    a_gt = np.sort(np.stack([gt.alpha_x, gt.alpha_y], -1), -1)[mask]
    a_fit = np.sort(np.stack([fit.alpha_x, fit.alpha_y], -1), -1)[mask]
    log_err = np.abs(np.log(np.maximum(a_fit, 1e-6)) - np.log(np.maximum(a_gt, 1e-6)))
    rel_err = np.abs(a_fit / np.maximum(a_gt, 1e-6) - 1)
    lobe = gt.rho_s.mean(axis=-1)[mask] >= VISIBLE_LOBE_RHO_S
    return {
        "normal_angle_deg_mean": float(ang.mean()),
        "normal_angle_deg_median": float(np.median(ang)),
        "roughness_log_error_mean": float(log_err.mean()),
        "roughness_rel_error_median": float(np.median(rel_err)),
        "roughness_rel_error_median_visible_lobe": float(np.median(rel_err[lobe])) if lobe.any() else None,
        "visible_lobe_texels": int(lobe.sum()),
        "rho_d_abs_error_mean": float(np.abs(fit.rho_d - gt.rho_d)[mask].mean()),
        "rho_s_abs_error_mean": float(np.abs(fit.rho_s - gt.rho_s)[mask].mean()),
        "texels": int(mask.sum()),
    }


def _score(renders: list[dict[str, Any]]) -> dict[str, Any]:
    return {"renders": renders,
            "psnr_db_mean": float(np.mean([r["psnr_db"] for r in renders])),
            "ssim_mean": float(np.mean([r["ssim"] for r in renders]))}


def comparison_image(rows: list[tuple[str, np.ndarray, np.ndarray, np.ndarray]]) -> np.ndarray:
    """Fig. 11-style grid: per render, ground truth | reconstruction | OLAT fit | two differences.

    Images are display-encoded floats in [0, 1]; the difference columns colour-code
    |image - ground truth| (mean over RGB) on the inferno scale, 0 .. DIFF_RANGE.
    """
    import cv2

    from pipeline.physics.layout_image import colormap

    h, w = rows[0][1].shape[:2]
    scale = max(1, 192 // max(h, w))
    cell_h, cell_w, label_h, pad = h * scale, w * scale, 18, 4
    heads = ["ground truth", "reconstruction", "OLAT fit", "|recon - gt|", "|OLAT - gt|"]
    out_h = label_h + len(rows) * (cell_h + label_h + pad)
    out_w = 5 * (cell_w + pad) + pad
    canvas = np.full((out_h, out_w, 3), 255, np.uint8)
    for j, head in enumerate(heads):
        x = pad + j * (cell_w + pad)
        cv2.putText(canvas, head, (x, 13), cv2.FONT_HERSHEY_SIMPLEX, 0.42, (0, 0, 0), 1,
                    cv2.LINE_AA)
    for i, (name, gt, rec, olat) in enumerate(rows):
        y = label_h + i * (cell_h + label_h + pad)
        cv2.putText(canvas, name, (pad, y + 13), cv2.FONT_HERSHEY_SIMPLEX, 0.42, (0, 0, 0), 1, cv2.LINE_AA)
        y += label_h
        cells = [np.round(np.clip(im, 0, 1) * 255).astype(np.uint8) for im in (gt, rec, olat)]
        for d in (rec, olat):
            diff = np.abs(d - gt).mean(axis=-1)
            cells.append(colormap(diff, 0.0, DIFF_RANGE))
        for j, cell in enumerate(cells):
            big = np.repeat(np.repeat(cell, scale, 0), scale, 1)
            x = pad + j * (cell_w + pad)
            canvas[y:y + cell_h, x:x + cell_w] = big
    return canvas


def run_demo_steps(out: str | Path, sample: str = DEFAULT_SAMPLE, *, rig: str = "mini",
                   model: str | None = None, resolution: int = DEFAULT_RESOLUTION,
                   binning: int | None = None, seed: int = 0, device: str = "cpu",
                   cancel: Callable[[], bool] | None = None,
                   renders: tuple[DemoRender, ...] = NOVEL_RENDERS, olat_rig: Any = None,
                   decode: str | None = None, sensor: SensorSetup | None = None,
                   true_rig: str | Any = None, rig_file: str | Path | None = None) -> Iterator[DemoEvent]:
    """The demo as a generator of progress events; writes everything into ``out``.

    ``rig``: a key of DEMO_RIGS, which gives the default ``model``, ``binning`` and OLAT rig.
    ``true_rig``: the rig the virtual devices really have (``perturbed:SEED``, a rig file, or a
    Rig; default the nominal rig); ``rig_file``: the rig the sessions record and the
    reconstruction believes (default the nominal rig); the model must be trained for it.
    ``olat_rig`` (a Rig, a subset of the rig's LEDs) shortens the OLAT capture for tests.
    ``decode``: the reconstruction's decode mode (default: reconstruct's).
    ``sensor``: the virtual sensor's effects and the corrections (default: all on).
    """
    from pipeline.acquisition.samples import load_sample
    from pipeline.maps.metrics import compare_renders, reference_exposure, to_display
    from pipeline.physics.layout_image import write_png
    from pipeline.physics.rig import load_rig
    from pipeline.reconstruct import DEFAULT_DECODE, reconstruct_steps
    from pipeline.validation.report import validate_session

    if rig not in DEMO_RIGS:
        raise LumistageError(f"the demo runs on {', '.join(DEMO_RIGS)}, not {rig!r}")
    setup = DEMO_RIGS[rig]
    binning = setup.binning if binning is None else binning
    decode = decode or DEFAULT_DECODE
    t_start, cpu_start = time.perf_counter(), time.process_time()
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    capture_rig, devices_rig = demo_rigs(setup, true_rig, rig_file)
    if olat_rig is None and setup.olat_rig is not None:
        if capture_rig.hash != load_rig(setup.rig).hash:
            raise LumistageError(f"--rig-file on {rig}: its OLAT ground truth is rig {setup.olat_rig!r}, a "
                                 f"subset of the nominal rig's LEDs, not of {capture_rig.name!r}")
        olat_rig = load_rig(setup.olat_rig)
    truth = load_sample(sample, resolution)
    from pipeline.ldae.modelio import load_model

    snapshot = out / "model"
    # a model of another rig is refused before anything is copied or captured
    _record_rigs(out, capture_rig, devices_rig, write=False)  # a resume with other rigs is refused first
    load_model(snapshot if (snapshot / "model.json").exists() else (model or setup.model), capture_rig)
    _record_rigs(out, capture_rig, devices_rig)
    model = str(snapshot_model(model or setup.model, snapshot))
    seconds: dict[str, float] = {}

    def timed(stage: str, steps: Iterator[Any], convert: Callable[[Any], DemoEvent]) -> Iterator[DemoEvent]:
        t = time.perf_counter()
        for ev in steps:
            if cancel is not None and cancel():
                raise CancelledError("demo cancelled")
            yield convert(ev)
        seconds[stage] = round(time.perf_counter() - t, 2)

    def from_reconstruct(stage: str) -> Callable[[Any], DemoEvent]:
        return lambda ev: DemoEvent(stage, ev.done, ev.total, ev.message)

    sensor = sensor or SensorSetup()
    flat = None
    if sensor.flat_field:  # calibrate it first, from the diffuse patch, as a lab would
        from pipeline.acquisition.session import Session
        from pipeline.calibration.flat_field import fit_flat_field

        uniform = np.full((FLAT_FIELD_IMAGES, capture_rig.num_leds), flat_field_level(capture_rig), np.uint8)
        yield from timed("flat_field", capture_virtual(out / "flat-session", capture_rig,
                                                       load_sample("diffuse-patch", resolution), olat=False,
                                                       model=model, binning=binning, seed=seed + 2,
                                                       cancel=cancel, stage="flat-field", sensor=sensor,
                                                       patterns=uniform, true_rig=devices_rig),
                         lambda e: e)
        flat, _ = fit_flat_field(Session.open(out / "flat-session"))
    yield from timed("capture", capture_virtual(out / "session", capture_rig, truth, olat=False,
                                                model=model, binning=binning, seed=seed, cancel=cancel,
                                                stage="capture", validation=VALIDATION_LIGHTS, sensor=sensor,
                                                flat=flat, true_rig=devices_rig),
                     lambda e: e)
    yield from timed("reconstruct", reconstruct_steps(out / "session", out / "maps", device, cancel=cancel,
                                                      decode=decode, saturation_mask=sensor.saturation_mask),
                     from_reconstruct("reconstruct"))
    yield from timed("olat_capture", capture_virtual(out / "olat-session", capture_rig, truth, olat=True,
                                                     model=model, binning=binning, seed=seed + 1,
                                                     cancel=cancel, stage="olat-capture", olat_rig=olat_rig,
                                                     sensor=sensor, flat=flat, true_rig=devices_rig),
                     lambda e: e)
    yield from timed("olat_fit", reconstruct_steps(out / "olat-session", out / "olat-maps", device,
                                                   cancel=cancel, saturation_mask=sensor.saturation_mask),
                     from_reconstruct("olat-fit"))

    t = time.perf_counter()
    rec, olat = load_maps(out / "maps"), load_maps(out / "olat-maps")
    gt = load_maps(out / "session" / "ground_truth")
    mask = _common_mask(rec, olat)
    gt_m, rec_m, olat_m = (replace(m, mask=mask) for m in (gt, rec, olat))
    scored: dict[str, list[dict[str, Any]]] = {"reconstruction": [], "olat": []}
    rows = []
    for i, r in enumerate(renders):
        yield DemoEvent("render", i, len(renders), f"rendering {r.name}")
        img_gt = render_maps(gt_m, r.light, r.view, device)
        img_rec = render_maps(rec_m, r.light, r.view, device)
        img_olat = render_maps(olat_m, r.light, r.view, device)
        for key, img in (("reconstruction", img_rec), ("olat", img_olat)):
            c = compare_renders(img_gt, img)
            scored[key].append({**r.describe(), "psnr_db": round(c["psnr_db"], 3),
                                "ssim": round(c["ssim"], 5),
                                "exposure_scale": c["exposure_scale"]})
        s = reference_exposure(img_gt)
        rows.append((r.name, to_display(img_gt, s), to_display(img_rec, s), to_display(img_olat, s)))
    write_png(out / "comparison.png", comparison_image(rows))
    seconds["render"] = round(time.perf_counter() - t, 2)
    t = time.perf_counter()
    yield DemoEvent("validate", 0, 1, "validating against the held-out photographs")
    validation = {key: _validation_summary(validate_session(out / "session", out / folder, device=device))
                  for key, folder in (("reconstruction", "maps"), ("olat", "olat-maps"))}
    seconds["validate"] = round(time.perf_counter() - t, 2)
    seconds["total"] = round(time.perf_counter() - t_start, 2)
    # CPU time of this process (all its threads): on a shared machine wall time says more about the others
    seconds["cpu_total"] = round(time.process_time() - cpu_start, 2)

    from pipeline.acquisition.session import Session

    info = Session.open(out / "session").manifest
    recon = _score(scored["reconstruction"])
    olat_score = _score(scored["olat"])
    report = {
        "format": REPORT_FORMAT, "version": REPORT_VERSION,
        "sample": sample, "rig": capture_rig.name, "model": info.get("model"), "decode": decode,
        "rig_file": _rig_summary(capture_rig), "true_rig": _rig_summary(devices_rig),
        "olat_rig": (olat_rig or capture_rig).name,
        "num_patterns": int(info["num_images"]), "map_resolution": list(gt.shape), "camera": info["camera"],
        "camera_noise": "virtual sensor: Poisson shot noise with a 10,000 e- full well (1 % of full scale at "
                        "full scale) plus 3 e- read noise, 12-bit, HDR bracketing",
        "sensor": asdict(sensor),
        "metric": "PSNR (peak 1) and SSIM (Gaussian 11x11, sigma 1.5) on sRGB-encoded renders, exposure "
                  "from the ground truth's 99th percentile, texels seen by both fits",
        **recon,
        "olat": olat_score,
        "gap_to_olat_db": round(olat_score["psnr_db_mean"] - recon["psnr_db_mean"], 3),
        "parameter_errors": {"reconstruction": parameter_errors(gt, rec, mask),
                             "olat": parameter_errors(gt, olat, mask)},
        "validation": {"photographs": VALIDATION_LIGHTS, "metric": "lumistage validate: each maps folder "
                       "rendered in the camera's image space under the session's held-out validation lights "
                       "and compared with those photographs (no ground truth)", **validation},
        "seconds": seconds,
        "files": {"model": "model", "rigs": RIGS_FILE, "session": "session", "maps": "maps",
                  "olat_session": "olat-session", "olat_maps": "olat-maps",
                  "comparison": "comparison.png", "validation": "maps/validation.json",
                  "validation_figure": "maps/validation.png"},
    }
    _atomic_json(out / "report.json", report)
    yield DemoEvent("done", 1, 1, f"wrote {out / 'report.json'}")


def demo_rigs(setup: DemoRig, true_rig: str | Any = None,
              rig_file: str | Path | None = None) -> tuple[Any, Any]:
    """(the rig the reconstruction believes, the rig the virtual devices have) of a demo.

    Both default to the demo rig's nominal rig file; ``true_rig`` is ``perturbed:SEED``, a rig
    name or file (pipeline.calibration.led_geometry.true_rig_from_spec), or a Rig."""
    from pipeline.calibration.led_geometry import true_rig_from_spec
    from pipeline.physics.rig import load_rig

    nominal = load_rig(setup.rig)
    believed = nominal if rig_file is None else load_rig(rig_file)
    if believed.num_leds != nominal.num_leds:
        raise LumistageError(f"--rig-file {rig_file}: rig {believed.name!r} has {believed.num_leds} LEDs, "
                             f"the demo's rig {nominal.name!r} {nominal.num_leds}")
    if true_rig is None:
        devices = nominal
    elif isinstance(true_rig, str):
        devices = true_rig_from_spec(true_rig, nominal)
    else:
        devices = true_rig
        if devices.num_leds != nominal.num_leds:
            raise LumistageError(f"true rig {devices.name!r} has {devices.num_leds} LEDs, rig "
                                 f"{nominal.name!r} {nominal.num_leds}")
    return believed, devices


def _rig_summary(rig: Any) -> dict[str, Any]:
    return {"name": rig.name, "hash": rig.hash, "path": rig.path,
            "version": int(rig.source.get("version", 1)),
            "description": str(rig.source.get("description", ""))}


RIGS_FILE = "rigs.json"  # which rigs a demo folder was made with (a resume must use the same)


def _record_rigs(out: Path, believed: Any, devices: Any, write: bool = True) -> None:
    """Record the two rigs in ``out`` (and the true rig's document); refuse to resume with others.

    ``write=False`` only checks."""
    from pipeline.physics.rig import save_rig_dict

    doc = {"rig_file": _rig_summary(believed), "true_rig": _rig_summary(devices)}
    path = out / RIGS_FILE
    if path.exists():
        old = json.loads(path.read_text(encoding="utf-8"))
        for key, label in (("rig_file", "rig file"), ("true_rig", "true rig")):
            was = old.get(key) or {}
            if was.get("hash") != doc[key]["hash"]:
                raise LumistageError(f"{out}: this demo folder was made with {label} {was.get('name')!r} "
                                     f"(hash {str(was.get('hash'))[:12]}), not {doc[key]['name']!r} (hash "
                                     f"{doc[key]['hash'][:12]}); use another --out")
        return
    if not write:
        return
    if devices.hash != believed.hash:  # self-contained: the rig the photographs really came from
        save_rig_dict(json.loads(json.dumps(devices.source)), out / "true_rig.json")
    _atomic_json(path, doc)


def _validation_summary(report: dict[str, Any]) -> dict[str, Any]:
    o = report["overall"]
    return {"psnr_db_mean": o["psnr_db_mean"], "ssim_mean": o["ssim_mean"], "psnr_db_min": o["psnr_db_min"],
            "relative_rms_mean": o["relative_rms_mean"],
            "per_photograph": [{k: p[k] for k in ("kind", "led", "psnr_db", "ssim")}
                               for p in report["photographs"]]}


def run_demo(out: str | Path, sample: str = DEFAULT_SAMPLE, **kwargs: Any) -> dict[str, Any]:
    """Run the demo to the end; returns the report (also in ``out/report.json``)."""
    for _ in run_demo_steps(out, sample, **kwargs):
        pass
    return read_report(Path(out) / "report.json")


def read_report(path: str | Path) -> dict[str, Any]:
    """Read a demo report, checking its format and version."""
    from pipeline.fileio import read_json

    return read_json(path, REPORT_FORMAT, REPORT_VERSION, missing=f"{path}: no demo report")
