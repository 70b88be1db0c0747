"""ChArUco camera calibration against the virtual rig's known camera."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.acquisition.geometry import PinholeCamera, pixel_positions
from pipeline.calibration.charuco import BoardSpec, calibrate_camera, detect, render_view, standard_views
from pipeline.errors import LumistageError


@pytest.fixture(scope="module")
def truth(mini_rig):
    """A camera that differs from the rig file: 3 % longer focal length, shifted centre, barrel distortion."""
    base = PinholeCamera.from_rig(mini_rig.camera).resized(512, 410)
    K = base.K.copy()
    K[0, 0] *= 1.03
    K[1, 1] *= 1.03
    K[0, 2] += 3.0
    K[1, 2] -= 2.0
    return PinholeCamera(512, 410, K, base.R, base.t + np.array([0.8, -0.5, 1.0]),
                         np.array([-0.05, 0.02, 0.0, 0.0, 0.0]))


@pytest.fixture(scope="module")
def result(truth):
    spec = BoardSpec()
    plane = render_view(truth, spec, spec.plane_pose(), supersample=2, seed=1)
    views = [render_view(truth, spec, pose, supersample=2, seed=2 + k)
             for k, pose in enumerate(standard_views(spec))]
    return calibrate_camera(spec, views, plane)


def test_rendered_corners_are_where_the_camera_projects_them(truth):
    spec = BoardSpec()
    pose = spec.plane_pose()
    obj, img = detect(spec, render_view(truth, spec, pose, supersample=3, noise=0))
    assert len(obj) == (spec.columns - 1) * (spec.rows - 1)
    uv = truth.project(obj @ pose[0].T + pose[1])
    assert np.sqrt(np.mean(np.sum((img - uv) ** 2, -1))) < 0.3


def test_focal_length_within_half_a_percent(result, truth):
    K = result.camera.K
    assert abs(K[0, 0] / truth.K[0, 0] - 1) < 0.005
    assert abs(K[1, 1] / truth.K[1, 1] - 1) < 0.005
    assert np.hypot(K[0, 2] - truth.K[0, 2], K[1, 2] - truth.K[1, 2]) < 8.0  # weakly constrained
    assert result.rms_px < 0.5 and result.views_used >= 8


def test_pixel_to_plane_mapping_is_recovered(result, truth, mini_rig):
    assert np.linalg.norm(result.camera.center - truth.center) < 2.5
    # at the session resolution (binning 4 of the calibration sensor): a fraction of a pixel
    want, valid = pixel_positions(truth, 128, 102)
    got, _ = pixel_positions(result.camera, 128, 102)
    err = np.linalg.norm(got - want, axis=-1)[valid]
    assert np.median(err) < 0.3 and err.max() < 1.0  # mm; one binned pixel is ~2.3 mm


def test_too_few_views_is_a_clear_error(truth):
    spec = BoardSpec()
    blank = np.full((410, 512), 90, np.uint8)
    with pytest.raises(LumistageError, match="at least 3 views"):
        calibrate_camera(spec, [blank, blank], blank)
