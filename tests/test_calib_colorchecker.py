"""ColorChecker detection (cv2.mcc) at any position, rotation and size, and the colour
calibration that uses it end to end on the virtual rig."""

from __future__ import annotations

import numpy as np
import pytest
from test_calib_radiometric import CROSSTALK, _capture

from pipeline.acquisition.samples import builtin_sample
from pipeline.calibration.chart_detection import detect_colorchecker
from pipeline.calibration.radiometric import fit_color
from pipeline.device import LedControllerClient, start_virtual_controller
from pipeline.errors import LumistageError
from pipeline.physics.colorchecker import CHART_SIZES, ChartPose, chart_albedo, reference_linear


def _photograph(size_name: str, pose: ChartPose, view_mm: float, shape=(360, 480), tilt=0.25):
    """A linear photograph of a chart on a grey table, through a pinhole looking down at the
    table obliquely (a homography plane -> pixels), supersampled 3 x 3 per pixel."""
    h, w = shape
    # pixel (u, v) -> plane (x, y): a perspective map with the far side (top rows) shrunk by ``tilt``
    ss = 3
    v, u = np.mgrid[0:h * ss, 0:w * ss] / ss + (0.5 / ss - 0.5)
    depth = 1 + tilt * (0.5 - v / h)  # > 1 at the top: farther away, more mm per pixel
    x = (u / w - 0.5) * view_mm * depth
    y = (0.5 - v / h) * view_mm * h / w * depth
    albedo = chart_albedo(CHART_SIZES[size_name], pose, x, y, background=0.18)
    lit = albedo * (0.6 + 0.4 * np.exp(-((u / w - 0.3) ** 2 + (v / h - 0.4) ** 2) * 3))[..., None]
    img = lit.reshape(h, ss, w, ss, 3).mean(axis=(1, 3))
    to_pixel = _plane_to_pixel(view_mm, shape, tilt)
    return img, to_pixel


def _plane_to_pixel(view_mm, shape, tilt):
    h, w = shape

    def to_pixel(xy):  # invert the map of _photograph for plane points
        x, y = xy[..., 0], xy[..., 1]
        # y = (0.5 - v/h) * view*h/w * (1 + tilt*(0.5 - v/h)): solve the quadratic in t = 0.5 - v/h
        a, b, c = tilt, 1.0, -y * w / (view_mm * h)
        t = (-b + np.sqrt(b * b - 4 * a * c)) / (2 * a)
        depth = 1 + tilt * t
        return np.stack([(x / (view_mm * depth) + 0.5) * w - 0.5, (0.5 - t) * h - 0.5], axis=-1)

    return to_pixel


@pytest.mark.parametrize("size_name, view_mm, seed", [("classic", 600.0, 1), ("passport", 230.0, 2),
                                                      ("mini", 170.0, 3)])
def test_the_chart_is_found_anywhere_and_rotated_with_its_patches_in_order(size_name, view_mm, seed):
    rng = np.random.default_rng(seed)
    size = CHART_SIZES[size_name]
    # the whole card in view at any turn: the view's nearest (shortest) side is 0.75 x 0.875 x view_mm
    room = max(0.0, (0.75 * 0.875 * view_mm - np.hypot(*size.card_mm)) / 2)
    for _ in range(3):
        pose = ChartPose(float(rng.uniform(0, 360)), tuple(float(v) for v in rng.uniform(-room, room, 2)))
        img, to_pixel = _photograph(size_name, pose, view_mm)
        det = detect_colorchecker(img, f"{size_name} at {pose}")
        # each detected patch i is where the chart's patch i lies (order and orientation right)
        a = np.deg2rad(pose.angle_deg)
        rot = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
        centres = size.patch_centers() @ rot.T + np.asarray(pose.center_mm)
        expected = to_pixel(centres)
        found = det.patch_quads.mean(axis=1)
        pitch_px = np.median(np.linalg.norm(np.diff(expected[:6], axis=0), axis=-1))
        assert np.max(np.linalg.norm(found - expected, axis=-1)) < 0.2 * pitch_px, (pose, found - expected)
        # the masks hold the patch's own colour (no card or table pixels): its chromaticity is
        # the reference's nearest among the 18 coloured patches (the light varies, the chroma not)
        chroma = lambda c: c / c.sum(axis=-1, keepdims=True)  # noqa: E731
        ref = chroma(reference_linear()[:18])
        for i, mask in enumerate(det.patch_masks(img.shape[:2])[:18]):
            assert mask.sum() >= 20, (size_name, pose, i, mask.sum())
            seen = chroma(img[mask].mean(axis=0))
            assert np.argmin(np.linalg.norm(ref - seen, axis=1)) == i, (size_name, i)


def test_a_photograph_without_a_chart_is_a_clear_error():
    leather = builtin_sample("leather", 128).rho_d
    with pytest.raises(LumistageError, match=r"leather photo: no ColorChecker found in the photograph; "
                                             r"place a ColorChecker \(Classic, Passport or Mini\)"):
        detect_colorchecker(leather, "leather photo")
    with pytest.raises(LumistageError, match="expected an RGB photograph"):
        detect_colorchecker(np.zeros((40, 40)), "grey")


@pytest.fixture(scope="module")
def device(mini_rig):
    handle = start_virtual_controller(mini_rig)
    client = LedControllerClient.open(handle.url)
    yield handle, client
    client.close()
    handle.stop()


# binning: the Mini's 11 mm patches need the full 0.5 mm pixels of mini's camera (binning 2 gives
# 4-pixel patch outlines and a 4.7 % residual); the Passport's 15 mm patches do at binning 2
@pytest.mark.parametrize("target, seed, binning",
                         [("colorchecker-mini", 3, 1), ("colorchecker-passport", 5, 2)])
def test_colour_calibration_with_the_chart_at_a_random_pose_on_the_virtual_rig(tmp_path, mini_rig, device,
                                                                              target, seed, binning):
    rng = np.random.default_rng(seed)
    size = CHART_SIZES[target.split("-")[1]]
    reach = max(0.0, (120 - np.hypot(*size.card_mm)) / 2)  # the whole card stays on the 120 mm sample
    pose = f"{rng.uniform(0, 360):.1f},{rng.uniform(-reach, reach):.1f},{rng.uniform(-reach, reach):.1f}"
    session = _capture(tmp_path / "checker", mini_rig, device, f"{target}@{pose}", binning=binning)
    M, info = fit_color(session)
    assert info["residual_rel_rms"] < 0.01, info
    # M undoes the camera's true colour mixing up to the level the albedo step sets
    composite = M @ CROSSTALK
    np.testing.assert_allclose(composite / np.mean(np.diag(composite)), np.eye(3), atol=0.015)
    assert len(info["patch_albedo"]["before"]) == 24 and len(info["patch_albedo"]["after"]) == 24
    assert info["detection"]["cost"] >= 0


def test_the_studio_colour_step_photographs_a_passport_at_a_random_pose_and_shows_24_patches(
        tmp_path, mini_rig, device, monkeypatch):
    from app.studio.calibration_jobs import target_session_job

    # the step draws its pose from an unseeded generator; seeded here to 46°, (0, 0.8) mm, a pose
    # that left a 3.7 % residual with the chart at 256 texels (calibration_jobs.CHART_TEXELS)
    unseeded = np.random.default_rng
    monkeypatch.setattr(np.random, "default_rng", lambda seed=None: unseeded(11 if seed is None else seed))
    from app.studio.panels.calibrate_panel import CalibratePanel
    from app.studio.workers import CancelToken

    handle, client = device
    patterns = np.random.default_rng(0).integers(0, 256, (3, mini_rig.num_leds)).astype(np.uint8)
    patterns[0] = 255
    job = target_session_job(CancelToken(), "color", mini_rig, client, handle, patterns,
                             tmp_path / "calibration.json")
    while True:
        try:
            next(job)
        except StopIteration as done:
            cal = done.value
            break
    sample = json_sample(tmp_path / "target-color")
    assert cal.color_info["residual_rel_rms"] < 0.01, sample
    assert sample == "colorchecker-passport@46,-0.0,0.8"  # placed at a pose of its own
    html = CalibratePanel._colour_swatches(cal.color_matrix, cal.color_info)
    assert html.count("background-color") == 3 * 24 and "corrected" in html


def json_sample(session_folder) -> str:
    import json

    return json.loads((session_folder / "manifest.json").read_text())["camera"]["sample"]
