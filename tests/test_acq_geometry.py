"""Pixel to sample-plane geometry: rays, binning, distortion, validation."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.acquisition.geometry import PinholeCamera, pixel_positions
from pipeline.errors import FileFormatError


def test_positions_project_back_to_their_pixels(mini_rig):
    cam = PinholeCamera.from_rig(mini_rig.camera)
    pos, valid = pixel_positions(mini_rig.camera, cam.width, cam.height)
    assert pos.shape == (205, 256, 3) and valid.shape == (205, 256)
    assert np.all(pos[..., 2] == 0)
    uv = cam.project(pos[valid])
    v, u = np.nonzero(valid)
    np.testing.assert_allclose(uv, np.stack([u, v], -1), atol=1e-6)
    # the principal point looks at the origin (the camera looks at the origin)
    centre = pos[102, 127]
    assert np.hypot(centre[0], centre[1]) < 1.0
    assert pos[valid][:, :2].max() <= 60 + 1e-9


def test_binning_keeps_the_geometry(mini_rig):
    full, _ = pixel_positions(mini_rig.camera, 256, 204)
    half, _ = pixel_positions(mini_rig.camera, 128, 102)
    block = full.reshape(102, 2, 128, 2, 3).mean(axis=(1, 3))
    # the binned pixel centre is the centre of its 2x2 block (up to perspective curvature)
    assert np.abs(block - half)[40:60, 50:80].max() < 0.05


def test_distortion_roundtrip(mini_rig):
    base = PinholeCamera.from_rig(mini_rig.camera)
    dist = np.array([-0.12, 0.05, 1e-3, -5e-4, 0])
    cam = PinholeCamera(base.width, base.height, base.K, base.R, base.t, dist)
    pos, valid = pixel_positions(cam, cam.width, cam.height)
    uv = cam.project(pos[valid])
    v, u = np.nonzero(valid)
    np.testing.assert_allclose(uv, np.stack([u, v], -1), atol=0.02)


def test_from_json_names_the_field(mini_rig):
    cam = PinholeCamera.from_rig(mini_rig.camera)
    doc = cam.to_json()
    back = PinholeCamera.from_json(doc, "f.json", "camera")
    np.testing.assert_allclose(back.K, cam.K)
    bad = {**doc, "R": np.eye(3).tolist()[:2]}
    with pytest.raises(FileFormatError, match=r"f.json: camera.R"):
        PinholeCamera.from_json(bad, "f.json", "camera")
    with pytest.raises(FileFormatError, match=r"camera.width"):
        PinholeCamera.from_json({**doc, "width": -1}, "f.json", "camera")
