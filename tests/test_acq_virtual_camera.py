"""The virtual camera: Eq. 3 per pixel, linearity in the LEDs, the sensor model."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from pipeline.acquisition.camera import FULL_SCALE
from pipeline.acquisition.samples import builtin_sample
from pipeline.acquisition.virtual_camera import SensorNoise, TrackedController, VirtualCamera
from pipeline.physics.lumitexel import RigTensors, render_lumitexels


@pytest.fixture(scope="module")
def scene(mini_rig):
    state = np.zeros(mini_rig.num_leds)
    sample = builtin_sample("glossy-checker", 64)
    cam = VirtualCamera(mini_rig, sample, lambda: state, binning=8, seed=3)
    return cam, state, sample


def test_pixel_equals_the_rendered_lumitexel_dot_pattern(scene, mini_rig):
    cam, _, sample = scene
    rng = np.random.default_rng(0)
    pattern = rng.integers(0, 256, mini_rig.num_leds) / 255.0
    img = cam.radiance(pattern)
    # recompute a few pixels independently: texel under the pixel's ray, full lumitexel, dot product
    flat = cam.pixels[:: max(1, cam.pixels.size // 7)]
    rays = cam.model.pixel_rays().reshape(-1, 3)[flat]
    c = cam.model.center
    hits = c + (-c[2] / rays[:, 2])[:, None] * rays
    h, w = sample.shape
    cols = np.floor((hits[:, 0] + 60) / 120 * w).astype(int)
    rows = np.floor((60 - hits[:, 1]) / 120 * h).astype(int)
    rt = RigTensors.from_rig(mini_rig, "cpu", torch.float64)
    t = lambda a: torch.as_tensor(np.asarray(a, dtype=np.float64))  # noqa: E731
    for ch in range(3):
        m = render_lumitexels(rt, t(np.c_[hits[:, :2], np.zeros(len(flat))]), t(sample.normal[rows, cols]),
                              t(sample.tangent[rows, cols]), t(sample.rho_d[rows, cols, ch]),
                              t(sample.rho_s[rows, cols, ch]), t(sample.alpha_x[rows, cols]),
                              t(sample.alpha_y[rows, cols])).numpy()
        np.testing.assert_allclose(img.reshape(-1, 3)[flat, ch], m @ pattern, rtol=2e-4)


def test_linear_in_the_leds_and_black_off_sample(scene, mini_rig):
    cam, _, _ = scene
    a = np.zeros(mini_rig.num_leds)
    b = np.zeros(mini_rig.num_leds)
    a[10], b[500] = 1.0, 0.5
    np.testing.assert_allclose(cam.radiance(a + b), cam.radiance(a) + cam.radiance(b), rtol=1e-5, atol=1e-7)
    off = np.ones((cam.height, cam.width), bool)
    off.reshape(-1)[cam.pixels] = False
    assert np.all(cam.radiance(np.ones(mini_rig.num_leds))[off] == 0)


def test_sensor_noise_statistics_saturation_and_seed(mini_rig):
    state = np.ones(mini_rig.num_leds)
    sample = builtin_sample("diffuse-patch", 32)
    cam = VirtualCamera(mini_rig, sample, lambda: state, binning=8, seed=5)
    radiance = cam.radiance()
    pix = cam.pixels
    t = 1000.0 / (radiance.reshape(-1, 3)[pix].mean() * cam.counts_per_unit_s)  # ~1000 counts
    frames = np.stack([cam.capture(t) for _ in range(200)])
    expect = radiance * t * cam.counts_per_unit_s
    sel = frames.reshape(200, -1, 3)[:, pix]
    mean = sel.mean(axis=0)
    np.testing.assert_allclose(mean, expect.reshape(-1, 3)[pix], rtol=0.01)
    conv = FULL_SCALE / cam.noise.full_well_e  # counts per electron
    var_expect = expect.reshape(-1, 3)[pix] * conv + (cam.noise.read_noise_e * conv) ** 2 + 1 / 12
    ratio = sel.var(axis=0).mean() / var_expect.mean()
    assert 0.9 < ratio < 1.1
    assert cam.capture(t * 100).max() == FULL_SCALE
    same = VirtualCamera(mini_rig, sample, lambda: state, binning=8, seed=5)
    np.testing.assert_array_equal(same.capture(t), VirtualCamera(mini_rig, sample, lambda: state, binning=8,
                                                                 seed=5).capture(t))
    quiet = VirtualCamera(mini_rig, sample, lambda: state, binning=8, noise=SensorNoise(enabled=False))
    np.testing.assert_allclose(quiet.capture(t) / (t * quiet.counts_per_unit_s), radiance, rtol=1e-5)


def test_tracked_controller_follows_what_was_shown(mini_rig):
    class Client:
        def __getattr__(self, name):
            return lambda *a, **k: None

    tc = TrackedController(Client(), mini_rig.num_leds)
    pats = np.zeros((2, mini_rig.num_leds), np.uint8)
    pats[1, 7] = 255
    tc.upload_and_verify(pats)
    tc.show(1)
    assert tc.led_state()[7] == 1.0 and tc.led_state().sum() == 1.0
    tc.set_leds([3], [51])
    assert tc.led_state()[3] == pytest.approx(0.2) and tc.led_state()[7] == 0
    tc.all_off()
    assert not tc.led_state().any()
