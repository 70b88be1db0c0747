"""``lumistage capture``: photograph a sample under a model's patterns (or one LED at a time)."""

from __future__ import annotations

import argparse
from typing import Any

RATIO_ALONE = "--ratio: only applies together with --exposure (a metered bracket uses ratio 8)"


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "capture", help="capture an HDR session under the model's patterns (or OLAT)",
        description="Upload and verify the lighting patterns, then for each one show it, bracket exposures, "
        "merge to HDR and write one float OpenEXR into the session folder (manifest.json records "
        "everything). --resume finishes an interrupted session.")
    p.add_argument("--rig", default=None, help="rig name or file (default mini; on --resume the session's)")
    p.add_argument("--model", default=None, help="model name (mini-16) or folder; not needed with --olat")
    p.add_argument("--device", default="virtual", help="LED controller: a pyserial URL, or virtual (default)")
    p.add_argument("--camera", default=None,
                   help="virtual[:SAMPLE] (SAMPLE: brushed-metal, glossy-checker, leather, woven-fabric, "
                   "colorchecker, diffuse-patch, or a maps folder), opencv:INDEX, or genicam[:SERIAL] (a "
                   "machine-vision camera through a GenTL producer; lumistage devices lists them) "
                   "(default virtual)")
    p.add_argument("--gentl", default=None, metavar="PATH",
                   help="genicam: the GenTL producer (.cti file, or a folder of them); default: the .cti "
                   "files in the folders of GENICAM_GENTL64_PATH")
    p.add_argument("--camera-size", default=None, metavar="WxH",
                   help="genicam, opencv: frame size to ask the camera for (GenICam Width/Height, centred)")
    p.add_argument("--fixed-exposure", type=float, default=None, metavar="S",
                   help="genicam: the camera's own exposure, s, for a camera whose exposure cannot be set "
                   "(no ExposureTime node); each photograph is then one frame")
    p.add_argument("--black-level", type=float, default=None, metavar="CODES",
                   help="genicam: BlackLevel to set (camera codes); default: the camera's, read back and "
                   "subtracted")
    p.add_argument("--out", required=True, help="session folder")
    p.add_argument("--resume", action="store_true", help="finish the session in --out")
    p.add_argument("--olat", action="store_true",
                   help="one LED at a time: over kang2018-gt for the kang2018 rig, all LEDs otherwise")
    p.add_argument("--olat-rig", default=None, help="rig whose LEDs OLAT samples (a subset of --rig)")
    p.add_argument("--binning", type=int, default=1,
                   help="virtual or genicam camera binning (2 = half resolution)")
    p.add_argument("--seed", type=int, default=0, help="virtual camera noise seed")
    p.add_argument("--sample-resolution", type=int, default=256, help="texels per side of a built-in sample")
    p.add_argument("--gain", type=float, default=1.0, help="sensor gain")
    p.add_argument("--exposure", type=float, default=None, help="longest exposure, s (default: metered)")
    p.add_argument("--ratio", type=float, default=None,
                   help="exposure ratio between bracket frames, with --exposure (default 8)")
    p.add_argument("--calibration", default=None, help="calibration.json whose camera model the session uses")
    p.add_argument("--virtual-crosstalk", default=None, metavar="9 NUMBERS",
                   help="virtual camera: true 3x3 colour mixing, row-major, comma separated (for "
                   "calibration demos)")
    p.add_argument("--virtual-response", type=float, default=1.0,
                   help="virtual camera: true sensitivity relative to its nominal one (calibration demos)")
    p.add_argument("--realtime", action="store_true", help="virtual camera takes as long as its exposures")
    p.add_argument("--validation", type=int, default=None, metavar="N",
                   help="also take N held-out validation photographs (single LEDs spread over the boards and "
                   "a few random patterns) for lumistage validate; with --resume, adds them to a finished "
                   "session without retaking anything")
    p.add_argument("--validation-seed", type=int, default=0, help="seed choosing the validation lights")
    g = p.add_argument_group("timing and radiometric corrections (docs/acquisition.md)")
    g.add_argument("--no-dark-frames", action="store_true", help="take and subtract no dark frames")
    g.add_argument("--flat-field", default=None, metavar="EXR",
                   help="flat field to divide every image by (lumistage calibrate flat-field)")
    g.add_argument("--meter", choices=("per-pattern", "once"), default="per-pattern",
                   help="meter every pattern (default), or once on the first")
    g.add_argument("--f-number", default="auto", metavar="auto|N",
                   help="virtual camera: the lens stop (f/4 to f/32 in full stops); auto (default) starts "
                   "wide open and stops down until no pattern clips at the shortest exposure")
    g.add_argument("--sensor-effects", action="store_true",
                   help="virtual camera: black level, dark current, fixed-pattern noise, vignetting")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    import sys
    from pathlib import Path

    from pipeline.acquisition.capture import run_capture
    from pipeline.acquisition.hdr import BracketSettings
    from pipeline.acquisition.session import Session, check_new_session_folder
    from pipeline.acquisition.setup import CameraSpec, model_patterns, open_capture_rig
    from pipeline.acquisition.validation_lights import choose_validation_lights
    from pipeline.errors import LumistageError
    from pipeline.physics.rig import load_rig

    _check_options(args)  # every value, before anything is opened or written
    crosstalk = _crosstalk(args.virtual_crosstalk)
    out = Path(args.out)
    sample_maps = None
    if args.resume:
        session = Session.open(out)
        _check_resume_options(args, session)
        rig = session.rig()
        if args.rig and load_rig(args.rig).hash != rig.hash:
            raise LumistageError(f"--rig {args.rig} differs from the rig of session {out}")
        cam_info = session.manifest["camera"]
        spec = CameraSpec.parse(args.camera or _recorded_camera(cam_info))
        if spec.kind == "virtual" and not args.camera:
            sample_maps = session.ground_truth_maps()
        binning = int(cam_info.get("binning", args.binning))
        seed = args.seed + 7919 * len(session.completed())  # fresh noise for the retaken images
    else:
        if not args.olat and not args.model:
            raise LumistageError("capture needs --model (or --olat)")
        check_new_session_folder(out)
        rig = load_rig(args.rig or "mini")
        spec = CameraSpec.parse(args.camera or "virtual")
        binning, seed = args.binning, args.seed
    _check_camera_options(args, spec.kind)
    options = _real_camera_options(args, spec.kind, session.manifest["camera"] if args.resume else None)
    if spec.kind == "virtual":
        options = {"true_response": args.virtual_response, "true_color_matrix": crosstalk,
                   "effects": _effects(args.sensor_effects)}
        f_number = _f_number(args.f_number)
        if f_number is not None:
            options["f_number"] = f_number
        if args.resume:  # the virtual camera keeps the response it was created with
            recorded = session.manifest["camera"]
            options = {"true_response": recorded.get("true_response", 1.0),
                       "true_color_matrix": recorded.get("true_color_matrix"),
                       "effects": _effects(recorded.get("effects"))}
    crig = open_capture_rig(rig, args.device, spec, binning=binning, seed=seed, gain=args.gain, **options,
                            sample_maps=sample_maps, realtime=args.realtime,
                            sample_resolution=args.sample_resolution)
    try:
        cam = crig.camera
        if not args.resume:
            camera_model = _camera_model(args.calibration, rig, cam)
            common = {"rig": rig, "camera": cam.describe(), "camera_model": camera_model,
                      "ground_truth": crig.sample, "calibration": args.calibration}
            if args.olat:
                olat_rig = load_rig(args.olat_rig) if args.olat_rig else (
                    load_rig("kang2018-gt") if rig.name == "kang2018" else rig)
                session = Session.create(out, kind="olat", olat_rig=olat_rig, **common)
            else:
                patterns, model_info = model_patterns(args.model, rig)
                session = Session.create(out, kind="patterns", patterns=patterns, model=model_info, **common)
        bracket = None
        if args.exposure is not None:
            bracket = BracketSettings(base_exposure_s=args.exposure, ratio=args.ratio or 8.0)
        lights = None
        if args.validation is not None:
            lights = choose_validation_lights(rig, args.validation, args.validation_seed)
        capture_options = _capture_options(args)
        for event in run_capture(session, cam, crig.controller, bracket=bracket, validation=lights,
                                 options=capture_options):
            if event.stage != "image" or event.done == event.total or event.done % 10 == 0:
                print(f"[{event.done}/{event.total}] {event.message}", flush=True)
            else:
                sys.stdout.flush()
    finally:
        crig.close()
    return 0


def _positive(name: str, value: float | None) -> None:
    import math

    from pipeline.errors import LumistageError

    if value is not None and not 0 < value < math.inf:
        raise LumistageError(f"{name}: {value} is not a positive number")


def _check_options(args: argparse.Namespace) -> None:
    """One-line errors naming the option, raised before any device, camera or folder is touched."""
    from pipeline.errors import LumistageError

    _positive("--gain", args.gain)
    _f_number(args.f_number)
    _positive("--exposure", args.exposure)
    _positive("--virtual-response", args.virtual_response)
    _positive("--fixed-exposure", args.fixed_exposure)
    _camera_size(args.camera_size)
    if args.black_level is not None and not 0 <= args.black_level < float("inf"):
        raise LumistageError(f"--black-level: {args.black_level} must be a number >= 0 (camera codes)")
    if args.ratio is not None and not 1 < args.ratio < float("inf"):
        raise LumistageError(f"--ratio: {args.ratio} must be a number above 1 (each bracket frame is "
                             "that many times shorter)")
    if args.ratio is not None and args.exposure is None and not args.resume:
        raise LumistageError(RATIO_ALONE)
    if args.seed < 0:
        raise LumistageError(f"--seed: {args.seed} must be >= 0")
    if args.binning < 1:
        raise LumistageError(f"--binning: {args.binning} must be >= 1")
    if args.validation is not None:  # the count and seed, before anything is opened
        from pipeline.acquisition.validation_lights import MAX_VALIDATION

        if not 1 <= args.validation <= MAX_VALIDATION:
            raise LumistageError(f"--validation: {args.validation} is not in 1..{MAX_VALIDATION}")
    if args.validation_seed < 0:
        raise LumistageError(f"--validation-seed: {args.validation_seed} must be >= 0")
    if not 8 <= args.sample_resolution <= 4096:
        raise LumistageError(f"--sample-resolution: {args.sample_resolution} is not in 8..4096")


def _recorded_camera(cam_info: dict) -> str:
    """The --camera value that took a session (resume uses the same camera)."""
    if cam_info["kind"] == "virtual":
        return "virtual"
    if cam_info["kind"] == "genicam":
        return f"genicam:{cam_info['serial']}" if cam_info.get("serial") else "genicam"
    return f"opencv:{cam_info.get('index', 0)}"


def _camera_size(text: str | None) -> tuple[int, int] | None:
    from pipeline.errors import LumistageError

    if text is None:
        return None
    w, x, h = text.lower().partition("x")
    if not (x and w.isdigit() and h.isdigit() and 0 < int(w) <= 65536 and 0 < int(h) <= 65536):
        raise LumistageError(f"--camera-size {text!r}: expected WIDTHxHEIGHT in pixels, e.g. 1368x1096")
    return int(w), int(h)


GENICAM_ONLY = ("--gentl", "--fixed-exposure", "--black-level")


def _check_camera_options(args: argparse.Namespace, kind: str) -> None:
    """A real camera's options with a camera that would ignore them are refused, not ignored."""
    from pipeline.errors import LumistageError

    given = {"--gentl": args.gentl, "--fixed-exposure": args.fixed_exposure,
             "--black-level": args.black_level, "--camera-size": args.camera_size}
    if _f_number(args.f_number) is not None and kind != "virtual":
        raise LumistageError(f"--f-number: the program sets the lens stop of a virtual camera only, not "
                             f"{kind}; set the lens by hand")
    for name in (*GENICAM_ONLY, "--camera-size"):
        allowed = ("genicam", "opencv") if name == "--camera-size" else ("genicam",)
        if given[name] is not None and kind not in allowed:
            raise LumistageError(f"{name}: applies to a {' or '.join(allowed)} camera, not {kind}")


def _real_camera_options(args: argparse.Namespace, kind: str, recorded: dict | None) -> dict:
    """Keyword options of the OpenCV or GenICam camera; on --resume, the recorded ones by default."""
    from pathlib import Path

    size = _camera_size(args.camera_size)
    if size is None and recorded is not None and kind == recorded.get("kind") and kind != "virtual":
        size = (int(recorded["width"]), int(recorded["height"]))
    options: dict = {}
    if kind in ("genicam", "opencv") and size is not None:
        options.update(width=size[0], height=size[1])
    if kind == "genicam":
        rec = recorded if recorded is not None and recorded.get("kind") == "genicam" else {}
        producer = rec.get("producer")
        gentl = args.gentl or (producer if producer and "," not in producer and Path(producer).is_file()
                               else None)
        options.update(gentl=gentl, black_level=args.black_level,
                       fixed_exposure_s=args.fixed_exposure if args.fixed_exposure is not None
                       else rec.get("fixed_exposure_s"))
    return options


def _check_resume_options(args: argparse.Namespace, session) -> None:  # type: ignore[no-untyped-def]
    """--resume keeps the bracket the session recorded: refuse options that would be ignored."""
    from pipeline.errors import LumistageError

    recorded = session.manifest.get("exposure")
    given = [name for name, value in (("--exposure", args.exposure), ("--ratio", args.ratio))
             if value is not None]
    if recorded and given:
        raise LumistageError(f"{given[0]}: session {session.folder} records its bracket (base "
                             f"{recorded.get('base_exposure_s')} s, ratio {recorded.get('ratio')}); --resume "
                             "keeps it, so leave out --exposure and --ratio")
    if args.ratio is not None and args.exposure is None:
        raise LumistageError(RATIO_ALONE)
    stop = session.manifest.get("aperture")
    if stop and args.f_number != "auto":
        number = stop.get("f_number") if isinstance(stop, dict) else None
        shown = f"f/{number:g}" if isinstance(number, (int, float)) else repr(stop)
        raise LumistageError(f"--f-number: session {session.folder} records its lens stop "
                             f"({shown}); --resume keeps it, so leave out --f-number")


def _crosstalk(text: str | None):  # type: ignore[no-untyped-def]
    import numpy as np

    from pipeline.errors import LumistageError

    if text is None:
        return None
    try:
        m = np.array([float(v) for v in text.split(",")]).reshape(3, 3)
    except ValueError:
        raise LumistageError(f"--virtual-crosstalk {text!r}: expected 9 comma-separated numbers") from None
    if not np.all(np.isfinite(m)):
        raise LumistageError(f"--virtual-crosstalk {text!r}: every number must be finite")
    return m


def _camera_model(calibration: str | None, rig, cam):  # type: ignore[no-untyped-def]
    from pipeline.acquisition.geometry import PinholeCamera

    if calibration:
        from pipeline.calibration.model import Calibration

        cal = Calibration.load(calibration)
        if cal.camera is None:
            from pipeline.errors import LumistageError

            raise LumistageError(f"{calibration}: holds no camera calibration "
                                 "(run lumistage calibrate camera)")
        return cal.camera.resized(cam.width, cam.height)
    return PinholeCamera.from_rig(rig.camera).resized(cam.width, cam.height)


def _effects(recorded: Any) -> Any:
    """The virtual sensor's effects: the defaults when asked for (True), a session's record, or none."""
    from pipeline.acquisition.sensor_model import SensorEffects

    if recorded is True:
        return SensorEffects()
    if isinstance(recorded, dict):
        return SensorEffects(**recorded)
    return SensorEffects.off()


def _capture_options(args: argparse.Namespace) -> Any:
    from pipeline.acquisition.capture import CaptureOptions
    from pipeline.exr import read_exr

    flat = None if not args.flat_field else read_exr(args.flat_field)
    return CaptureOptions(dark_frames=not args.no_dark_frames, flat_field=flat, meter=args.meter,
                          aperture="auto" if _f_number(args.f_number) is None else "fixed")


def _f_number(text: str) -> float | None:
    """--f-number: None for auto, else one of the virtual lens' stops."""
    from pipeline.acquisition.virtual_camera import F_STOPS
    from pipeline.errors import LumistageError

    if text == "auto":
        return None
    try:
        value = float(text.removeprefix("f/"))
    except ValueError:
        value = float("nan")
    if value not in F_STOPS:
        raise LumistageError(f"--f-number {text!r}: expected auto or one of the lens' stops "
                             f"{', '.join(f'{f:g}' for f in F_STOPS)}")
    return value
