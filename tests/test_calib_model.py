"""calibration.json: round trip, validation, application to the rig, and the calibrate commands."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from app.cli.main import main
from pipeline.acquisition.geometry import PinholeCamera
from pipeline.acquisition.session import Session
from pipeline.calibration.charuco import BoardSpec, render_view, standard_views
from pipeline.calibration.model import Calibration
from pipeline.errors import FileFormatError, LumistageError
from pipeline.physics.rig import load_rig


def test_round_trip_and_application(tmp_path, mini_rig):
    cal = Calibration.new(mini_rig)
    cal.color_matrix = np.array([[1.1, -0.1, 0], [0, 1, 0], [0, -0.05, 1.05]])
    cal.albedo_scale = 1.25
    cal.led_power = np.linspace(0.9, 1.1, mini_rig.num_leds)
    cam = PinholeCamera.from_rig(mini_rig.camera)
    cal.camera = PinholeCamera(cam.width, cam.height, cam.K, cam.R, cam.t + np.array([1.0, 0, 0]), cam.dist)
    cal.save(tmp_path / "c.json")
    back = Calibration.load(tmp_path / "c.json")
    np.testing.assert_allclose(back.color_matrix, cal.color_matrix)
    np.testing.assert_allclose(back.led_power, cal.led_power)
    assert back.albedo_scale == 1.25
    np.testing.assert_allclose(back.correct(np.ones(3)), 1.25 * cal.color_matrix @ np.ones(3))
    rig = back.apply_to_rig(mini_rig)
    np.testing.assert_allclose(rig.power, mini_rig.power * cal.led_power)
    np.testing.assert_allclose(rig.camera.position, cal.camera.center, atol=1e-9)
    np.testing.assert_allclose(PinholeCamera.from_rig(rig.camera).R, cal.camera.R, atol=1e-9)
    with pytest.raises(LumistageError, match="made for rig 'mini'"):
        back.check_rig(load_rig("kang2018-gt"))


@pytest.mark.parametrize("change, field", [
    ({"format": "x"}, "format"), ({"version": 2}, "version"), ({"rig": None}, "rig"),
    ({"albedo": {"scale": -1}}, "albedo.scale"), ({"color": {"matrix": [[1, 0], [0, 1]]}}, "color.matrix"),
    ({"color": {"matrix": [[0, 0, 0]] * 3}}, "singular"), ({"leds": {"relative_power": [1, -2]}}, "leds"),
])
def test_bad_files_name_the_field(tmp_path, mini_rig, change, field):
    doc = Calibration.new(mini_rig).to_json()
    (tmp_path / "c.json").write_text(json.dumps({**doc, **change}))
    with pytest.raises(FileFormatError, match=field):
        Calibration.load(tmp_path / "c.json")


def test_calibrate_camera_from_photographs_then_capture_with_it(tmp_path, mini_rig, capsys):
    spec = BoardSpec()
    truth = PinholeCamera.from_rig(mini_rig.camera).resized(512, 410)
    views = tmp_path / "views"
    views.mkdir()
    for k, pose in enumerate(standard_views(spec)[:6]):
        cv2.imwrite(str(views / f"v{k}.png"), render_view(truth, spec, pose, seed=k))
    cv2.imwrite(str(tmp_path / "plane.png"), render_view(truth, spec, spec.plane_pose(), seed=9))
    out = tmp_path / "calibration.json"
    assert main(["calibrate", "camera", "--images", str(views), "--plane", str(tmp_path / "plane.png"),
                 "--out", str(out)]) == 0
    assert "reprojection RMS" in capsys.readouterr().out
    cal = Calibration.load(out)
    assert cal.camera.width == 512 and cal.camera_info["views"] >= 5
    session_dir = tmp_path / "s"
    assert main(["capture", "--model", "mini-16", "--camera", "virtual:diffuse-patch", "--binning", "8",
                 "--calibration", str(out), "--out", str(session_dir)]) == 0
    session = Session.open(session_dir)
    assert session.camera_model().width == 32  # the calibrated camera, rescaled to the session
    assert session.manifest["calibration"]["sha256"]
    assert main(["calibrate", "albedo", str(session_dir), "--albedo", "0.8", "--out", str(out)]) == 0
    cal = Calibration.load(out)
    assert cal.camera is not None and 0.9 < cal.albedo_scale < 1.1  # ideal virtual camera: scale ~1
    assert main(["calibrate", "leds", str(session_dir), "--out", str(out)]) == 1
    assert "needs an OLAT session" in capsys.readouterr().err
