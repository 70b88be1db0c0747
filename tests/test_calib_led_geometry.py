"""LED geometry calibration (issue 16): flat-mirror triangulation and the diffuse-patch fit,
end to end on the virtual rig with a perturbed true rig."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from pipeline.acquisition.geometry import PinholeCamera
from pipeline.acquisition.mirror_target import (
    MirrorPose,
    VirtualMirrorCamera,
    mirror_image_visible,
    mirror_poses,
)
from pipeline.acquisition.virtual_camera import SensorNoise
from pipeline.calibration.led_geometry import (
    CalibrationDataError,
    find_highlight,
    perturbed_rig,
    reflected_line,
    triangulate,
    true_rig_from_spec,
)
from pipeline.errors import LumistageError
from pipeline.physics.rig import load_rig


def test_triangulation_of_exact_lines_and_refusals() -> None:
    x = np.array([10.0, -20.0, 150.0])
    rng = np.random.default_rng(0)
    lines = []
    for _ in range(3):
        d = rng.normal(size=3)
        d /= np.linalg.norm(d)
        lines.append((x + 37.0 * d, d))
    est, rms = triangulate(lines)
    assert np.allclose(est, x, atol=1e-9) and rms < 1e-9
    with pytest.raises(CalibrationDataError, match="1 mirror pose"):
        triangulate(lines[:1])
    with pytest.raises(CalibrationDataError, match="parallel"):
        triangulate([lines[0], (lines[0][0] + 5.0, lines[0][1])])


def test_highlight_centroid_none_and_saturation() -> None:
    img = np.zeros((40, 50, 3))
    assert find_highlight(img, 4095.0) is None
    img[20, 30] = 1000.0
    img[20, 31] = 1000.0
    spot = find_highlight(img, 4095.0)
    assert spot is not None and np.allclose(spot.uv, [30.5, 20.0]) and np.allclose(spot.total, 2000.0)
    img[20, 30] = 4095.0
    with pytest.raises(CalibrationDataError, match="saturated"):
        find_highlight(img, 4095.0)


def test_mirror_photograph_shows_the_led_where_the_reflection_predicts() -> None:
    """Noise-free render: the LED's image centroid is the projection of its mirror image, and the
    reflected line through it passes the LED (the triangulation's premise)."""
    rig = perturbed_rig(load_rig("mini"), 3)
    pose = mirror_poses(rig)[7]
    state = np.zeros(rig.num_leds)
    cam = VirtualMirrorCamera(rig, pose, lambda: state, noise=SensorNoise(enabled=False))
    seen = np.flatnonzero(mirror_image_visible(pose, cam.model, rig.positions, 4.0))
    assert seen.size > 5
    for led in seen[:: max(1, seen.size // 4)]:
        state[:] = 0
        state[led] = 1.0
        img = cam.capture(1e-6)
        spot = find_highlight(img, 4095.0)
        assert spot is not None
        expect = cam.model.project(pose.reflect_point(rig.positions[led])[None])[0]
        assert np.linalg.norm(spot.uv - expect) < 0.05
        p, d = reflected_line(cam.model, pose, spot.uv)
        off = (np.eye(3) - np.outer(d, d)) @ (rig.positions[led] - p)
        assert np.linalg.norm(off) < 0.05  # mm
    # an LED behind the mirror is not in the picture at all
    behind = MirrorPose(pose.center, -pose.normal, pose.half_size)
    cam_b = VirtualMirrorCamera(rig, behind, lambda: state, noise=SensorNoise(enabled=False))
    assert cam_b.radiance().max() == 0.0


def test_mirror_poses_see_every_led_twice_but_few() -> None:
    rig = load_rig("mini")
    cam = PinholeCamera.from_rig(rig.camera).resized(512, 410)
    views = np.sum([mirror_image_visible(p, cam, rig.positions, 4.0) for p in mirror_poses(rig)], axis=0)
    assert np.mean(views >= 2) > 0.99  # docs/calibration.md names the few that are not


def test_cli_calibrates_a_subset_of_a_perturbed_rig(tmp_path: Path,
                                                    capsys: pytest.CaptureFixture[str]) -> None:
    from app.cli.main import main

    out, report = tmp_path / "cal-rig.json", tmp_path / "report.json"
    rc = main(["calibrate", "led-geometry", "--virtual", "--rig", "mini", "--true-rig", "perturbed:5",
               "--every", "160", "--binning", "2", "--out", str(out), "--report", str(report)])
    assert rc == 0
    text = capsys.readouterr().out
    assert "position error: median" in text and "models must be retrained" in text
    fig = json.loads(report.read_text())
    assert fig["leds_calibrated"] == 4
    assert fig["position_error_mm"]["median"] <= 0.3
    assert fig["normal_error_deg"]["median"] <= 0.5
    assert fig["profile_error_rel"]["median"] <= 0.02
    assert fig["nominal"]["position_error_mm"]["median"] > 1.0  # the perturbation was real
    cal = load_rig(out)
    nominal = load_rig("mini")
    true = perturbed_rig(nominal, 5)
    assert cal.source["version"] == 2 and cal.hash != nominal.hash
    leds = np.arange(0, 640, 160)
    assert np.all(np.linalg.norm(cal.positions[leds] - true.positions[leds], axis=1) < 0.3)
    others = np.setdiff1d(np.arange(640), leds)
    assert np.allclose(cal.positions[others], nominal.positions[others])  # not measured: nominal


def test_cli_refuses_what_it_cannot_do(capsys: pytest.CaptureFixture[str]) -> None:
    from app.cli.main import main
    from pipeline.calibration.led_virtual import select_leds

    assert main(["calibrate", "led-geometry", "--out", "x.json"]) != 0
    assert "only --virtual" in capsys.readouterr().err
    rig = load_rig("mini")
    with pytest.raises(LumistageError, match="boards left, right"):
        select_leds(rig, 1, "ceiling")
    with pytest.raises(LumistageError, match="--every"):
        select_leds(rig, 0)
    for bad in ("perturbed:x", "perturbed:-1", "perturbedx:1"):
        with pytest.raises(LumistageError, match="perturbed:SEED"):
            true_rig_from_spec(bad, rig)
    with pytest.raises(LumistageError, match="same LEDs"):
        true_rig_from_spec("kang2018-gt", rig)
    assert true_rig_from_spec("perturbed:5", rig).hash == perturbed_rig(rig, 5).hash
    assert len(select_leds(rig, 8, "top")) == 24
