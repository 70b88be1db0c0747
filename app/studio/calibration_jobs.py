"""Worker jobs for the Calibrate panel: they drive ``pipeline.calibration`` the way
``lumistage calibrate`` does, and on the virtual rig also photograph the calibration targets.

Each job updates its own part of ``calibration.json`` (``load_or_new`` keeps the others) and
returns the saved ``Calibration``. Target photographs (ColorChecker, diffuse patch) are capture
sessions like any other, kept beside the calibration file so a fit can be re-run from disk.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

from app.studio.parts import need_attr
from app.studio.settings import DEFAULTS

BOARD = "9x7:12:9"  # COLUMNSxROWS:SQUARE_MM:MARKER_MM, the command line's default board
TARGETS = {"color": "colorchecker-passport", "albedo": "diffuse-patch", "leds": "diffuse-patch"}


def board_spec(text: str = BOARD):
    spec_cls = need_attr("pipeline.calibration.charuco", "BoardSpec", "Camera calibration")
    grid, square, marker = text.split(":")
    cols, rows = (int(v) for v in grid.lower().split("x"))
    return spec_cls(cols, rows, float(square), float(marker))


VIRTUAL_SENSOR_WIDTH = 1024  # px: the virtual ChArUco photographs' sensor, about (mini's camera x 2)


def camera_job(token, rig, cal_path: Path, images: Path | None = None, plane: Path | None = None,
               scale: int | None = None):
    """Intrinsics and pose from ChArUco views: rendered by the virtual rig, or a folder of photos.

    ``scale``: the virtual sensor's resolution x the rig camera's; default the whole multiple
    nearest ``VIRTUAL_SENSOR_WIDTH`` (2 on mini; 1 on kang2018, whose 2736 px camera at 2x made
    each view 96 Mpx, minutes a view)."""
    import cv2

    from pipeline.errors import LumistageError

    charuco = "pipeline.calibration.charuco"
    calibrate = need_attr(charuco, "calibrate_camera", "Camera calibration")
    load_or_new = need_attr("pipeline.calibration.model", "load_or_new", "Calibration")
    spec = board_spec()
    if images is None:
        render = need_attr(charuco, "render_view", "Camera calibration")
        poses = need_attr(charuco, "standard_views", "Camera calibration")(spec)
        pinhole = need_attr("pipeline.acquisition.geometry", "PinholeCamera", "Camera calibration")
        base = pinhole.from_rig(rig.camera)
        if scale is None:
            scale = max(1, round(VIRTUAL_SENSOR_WIDTH / base.width))
        truth = base.resized(base.width * scale, base.height * scale)
        yield (0, len(poses) + 2, "photographing the board on the sample plane")
        plane_img = render(truth, spec, spec.plane_pose(), supersample=2, seed=1)
        views = []
        for k, pose in enumerate(poses):
            yield (k + 1, len(poses) + 2, f"photographing tilted view {k + 1}/{len(poses)}")
            views.append(render(truth, spec, pose, supersample=2, seed=2 + k))
    else:
        paths = sorted(p for p in Path(images).iterdir() if p.suffix.lower() in (".png", ".jpg", ".jpeg"))
        if not paths or plane is None:
            raise LumistageError(f"{images}: needs ChArUco photographs and the plane photograph")
        views = [cv2.imread(str(p), cv2.IMREAD_GRAYSCALE) for p in paths]
        plane_img = cv2.imread(str(plane), cv2.IMREAD_GRAYSCALE)
        for p, v in zip([*paths, plane], [*views, plane_img], strict=True):
            if v is None:
                raise LumistageError(f"{p}: not a readable image")
    yield (1, 1, "detecting corners and calibrating")
    result = calibrate(spec, views, plane_img)
    cal = load_or_new(cal_path, rig)
    cal.camera = result.camera
    cal.camera_info = {"rms_px": result.rms_px, "views": result.views_used, "corners": result.corners,
                       "board": vars(spec)}
    cal.save(cal_path)
    return cal


def target_session_job(token, step: str, rig, client, virtual, patterns, cal_path: Path,
                       session_folder: Path | None = None, albedo: float = 0.8, binning: int = 2):
    """Colour, albedo or LED power. On the virtual rig the target is photographed first (a session
    next to calibration.json); otherwise ``session_folder`` is a session of the target."""
    session_cls = need_attr("pipeline.acquisition.session", "Session", "Calibration")
    load_or_new = need_attr("pipeline.calibration.model", "load_or_new", "Calibration")
    radiometric = "pipeline.calibration.radiometric"
    if session_folder is None:
        from pipeline.errors import LumistageError

        if virtual is None:
            raise LumistageError(f"the {step} calibration needs a session of the target: capture one "
                                 "and pick it, or connect to the virtual rig")
        session_folder = Path(cal_path).parent / f"target-{step}"
        yield from _capture_target(token, step, rig, client, virtual, patterns, session_folder, binning)
    session = session_cls.open(session_folder)
    yield (1, 1, f"fitting the {step} calibration")
    cal = load_or_new(cal_path, session.rig())
    if step == "color":
        cal.color_matrix, cal.color_info = need_attr(radiometric, "fit_color", "Colour calibration")(session)
    elif step == "albedo":
        fit = need_attr(radiometric, "fit_albedo", "Albedo calibration")
        cal.albedo_scale, cal.albedo_info = fit(session, albedo, cal.color_matrix)
    else:
        fit = need_attr(radiometric, "fit_led_power", "LED calibration")
        cal.led_power, cal.led_info = fit(session, albedo, cal.color_matrix, cal.albedo_scale)
    cal.save(cal_path)
    return cal


# The chart's texels across the 120 mm sample. At 256 (the samples' default) 2 of 6 poses gave a
# 3.2-3.7 % colour residual on mini at binning 2 (poses 46,-0.0,0.8 and the one of seed 5);
# 192, 224, 240, 288, 320 and 480 gave 0.14-0.22 % at the same poses. The cause is not found
# (session 9); 240 is what tests/test_calib_colorchecker.py validates at random poses.
CHART_TEXELS = 240


def _capture_target(token, step, rig, client, virtual, patterns, folder: Path, binning: int):
    """Photograph the target on the virtual rig: patterns for colour/albedo, OLAT for LEDs."""
    import shutil

    from app.studio.panels.capture_panel import _TokenBridge

    load_sample = need_attr("pipeline.acquisition.samples", "load_sample", "The virtual camera")
    camera_cls = need_attr("pipeline.acquisition.virtual_camera", "VirtualCamera", "The virtual camera")
    session_cls = need_attr("pipeline.acquisition.session", "Session", "Calibration")
    run_capture = need_attr("pipeline.acquisition.capture", "run_capture", "Calibration")
    name = TARGETS[step]
    if step == "color":  # the chart lies wherever a technician put it: found in the photograph
        import numpy as np

        angle, dx, dy = np.random.default_rng().uniform((0, -4, -4), (360, 4, 4))
        name = f"{name}@{angle:.0f},{dx:.1f},{dy:.1f}"
    target = load_sample(name, CHART_TEXELS) if step == "color" else load_sample(name)
    camera = camera_cls(rig, target, virtual.controller.led_state, seed=0, binning=binning)
    if (folder / "manifest.json").exists():
        shutil.rmtree(folder)  # a fresh photograph of the target each time it is calibrated
    kind = "olat" if step == "leds" else "patterns"
    session = session_cls.create(folder, rig=rig, kind=kind, camera=camera.describe(),
                                 camera_model=camera.model,
                                 patterns=patterns if kind == "patterns" else None)
    try:
        for event in run_capture(session, camera, client, token=_TokenBridge(token)):
            yield (event.done, event.total, f"target: {event.message}")
    finally:
        camera.close()


# LED geometry on the virtual rig: a small LED subset so the studio run takes well under a minute
# (every 40th LED of mini: 16 LEDs, 89 photographs, ~25 s on a loaded 2-core machine), and a true
# rig the virtual devices really have, perturbed from the nominal one, so the figures mean something.
LED_EVERY = int(DEFAULTS["led_geometry_every"])
LED_TRUE_RIG = str(DEFAULTS["led_geometry_true_rig"])


@dataclass
class LedGeometryResult:
    """What the Calibrate step shows after an LED geometry run, and the files it wrote."""

    nominal: Any  # the rig calibrated (the one in use when the run started)
    true_rig: Any  # the virtual rig's true rig (None on a real rig)
    true_rig_text: str
    calibration: Any  # pipeline.calibration.led_capture.LedCalibration
    rows: list  # led_report.LedRow per LED asked for
    curves: list  # led_report.PsiCurve of a few LEDs
    figures: dict | None  # led_virtual.figures against the true rig
    rig_path: Path  # the calibrated rig file written
    report_path: Path
    rig_hash: str
    seconds: float


def calibrated_name(rig) -> str:
    """The calibrated rig's name: ``mini-calibrated`` (once, when a calibrated rig is calibrated again)."""
    return rig.name if rig.name.endswith("-calibrated") else f"{rig.name}-calibrated"


def led_rig_file(cal_dir: Path, nominal) -> Path:
    """Where a studio run writes the calibrated rig: beside the rig's calibration.json."""
    return Path(cal_dir) / f"{calibrated_name(nominal)}.json"


def led_geometry_job(token, nominal, client, virtual, cal_dir: Path, every: int = LED_EVERY,
                     true_rig_text: str = LED_TRUE_RIG, binning: int = 1, frames: int = 4):
    """Positions (flat mirror at its poses), then normals, power and Ψ (diffuse patch), of every
    ``every``-th LED of ``nominal``; yields ``LedProgress`` per photograph and returns a
    ``LedGeometryResult``. The virtual rig's cameras photograph ``true_rig_text``'s rig through
    the open controller; a real mirror stage is not wired in (the command line says the same)."""
    import json
    import time

    from pipeline.errors import LumistageError

    virtual_mod = "pipeline.calibration.led_virtual"
    if virtual is None or client is None:
        raise LumistageError("LED geometry calibration runs on the virtual rig only: a real rig's mirror "
                             "stage poses are not wired in yet (docs/calibration.md); connect to virtual")
    run_virtual = need_attr(virtual_mod, "run_virtual", "LED geometry calibration")
    select_leds = need_attr(virtual_mod, "select_leds", "LED geometry calibration")
    figures = need_attr(virtual_mod, "figures", "LED geometry calibration")
    true_rig = need_attr("pipeline.calibration.led_geometry", "true_rig_from_spec",
                         "LED geometry calibration")(true_rig_text, nominal)
    report = "pipeline.calibration.led_report"
    rig_mod = "pipeline.physics.rig"
    t0 = time.monotonic()
    leds = select_leds(nominal, every)
    cal = yield from run_virtual(nominal, true_rig, leds, binning=binning, patch_frames=frames,
                                 client=client, led_state=virtual.controller.led_state)
    token.checkpoint()  # a cancel after the last photograph writes nothing
    doc = cal.rig_document(nominal, f"{nominal.name} calibrated in the studio's Calibrate step "
                           f"({len(cal.fits)} of {nominal.num_leds} LEDs measured; virtual rig, true rig "
                           f"{true_rig_text})")
    doc["name"] = calibrated_name(nominal)
    out = led_rig_file(cal_dir, nominal)
    out.parent.mkdir(parents=True, exist_ok=True)
    need_attr(rig_mod, "save_rig_dict", "LED geometry calibration")(doc, out)
    fig = figures(nominal, true_rig, cal)
    report_path = out.with_name(out.stem + "-report.json")
    report_path.write_text(json.dumps(fig, indent=1) + "\n", encoding="utf-8")
    rows = need_attr(report, "led_rows", "LED geometry calibration")(nominal, cal, true_rig)
    picks = need_attr(report, "plotted_leds", "LED geometry calibration")(cal)
    curves = need_attr(report, "psi_curves", "LED geometry calibration")(nominal, cal, picks, true_rig)
    saved = need_attr(rig_mod, "load_rig", "LED geometry calibration")(out)
    return LedGeometryResult(nominal, true_rig, true_rig_text, cal, rows, curves, fig, out, report_path,
                             saved.hash, time.monotonic() - t0)
