"""HDR bracketing and merging against known radiance."""

from __future__ import annotations

import numpy as np

from pipeline.acquisition.camera import FULL_SCALE
from pipeline.acquisition.hdr import DARK, SATURATED, BracketSettings, capture_bracket, merge_bracket


def _sensor(radiance, t, rng, read=1.2):
    e = rng.poisson(radiance * t).astype(float) + rng.normal(0, read, radiance.shape)
    return np.clip(np.round(e), 0, FULL_SCALE)


def test_merge_recovers_known_radiance_over_six_decades():
    rng = np.random.default_rng(1)
    radiance = np.logspace(1, 7, 64 * 64 * 3).reshape(64, 64, 3)  # counts per second
    times = [0.1, 0.1 / 16, 0.1 / 256, 0.1 / 4096]
    frames = [_sensor(radiance, t, rng) for t in times]
    hdr = merge_bracket(frames, times)
    good = hdr.flags == 0
    # below the noise floor (8 counts in the unsaturated frames) exactly where radiance is tiny
    assert np.all(good[radiance > 200]) and np.mean(hdr.flags[radiance < 15] == DARK) > 0.95
    # the error is shot plus read noise of the frames used: unbiased, z-scores of unit spread
    t = np.asarray(times).reshape(-1, 1, 1, 1)
    used = np.stack(frames) < FULL_SCALE * 0.97
    total_t = np.sum(np.where(used, t, 0), axis=0)
    sigma = np.sqrt(radiance * total_t + used.sum(axis=0) * 1.2**2) / total_t
    z = (hdr.radiance - radiance) / sigma
    bright = good & (radiance * 0.1 > 1000)
    assert abs(z[bright].mean()) < 0.05 and 0.9 < z[bright].std() < 1.1
    assert np.median(np.abs(hdr.radiance - radiance)[bright] / radiance[bright]) < 0.03
    # the lowest radiance (~1 count in the longest frame) is flagged as below the noise floor
    assert hdr.flags[0, 0, 0] & DARK
    assert not np.any(hdr.flags & SATURATED)


def test_merge_flags_saturation_and_keeps_a_lower_bound():
    frames = [np.full((2, 2, 3), FULL_SCALE), np.full((2, 2, 3), FULL_SCALE)]
    hdr = merge_bracket(frames, [0.1, 0.01])
    assert np.all(hdr.flags == SATURATED)
    np.testing.assert_allclose(hdr.radiance, FULL_SCALE / 0.01)


def test_merge_is_the_ml_estimate():
    # two unsaturated frames: sum of counts over sum of times
    hdr = merge_bracket([np.full((1, 1, 3), 1000.0), np.full((1, 1, 3), 130.0)], [0.1, 0.0125])
    np.testing.assert_allclose(hdr.radiance, 1130.0 / 0.1125, rtol=1e-6)


class _Cam:
    width, height, gain = 4, 4, 1.0
    min_exposure_s, max_exposure_s = 1e-6, 10.0

    def __init__(self, radiance):
        self.radiance = radiance
        self.taken = []

    def capture(self, t):
        self.taken.append(t)
        return np.clip(self.radiance * t, 0, FULL_SCALE).astype(np.float32)


def test_adaptive_bracket_adds_frames_until_nothing_saturates():
    cam = _Cam(np.full((4, 4, 3), 1e6))
    frames, times = capture_bracket(cam, BracketSettings(base_exposure_s=0.1, ratio=10, max_frames=8))
    assert times[-1] * 1e6 < FULL_SCALE * 0.97 <= times[-2] * 1e6
    assert len(frames) == len(times) == 3
    dim = _Cam(np.full((4, 4, 3), 100.0))
    _, times = capture_bracket(dim, BracketSettings(base_exposure_s=0.1))
    assert len(times) == 2  # the paper's two exposures when nothing saturates
    hdr = merge_bracket(*capture_bracket(cam, BracketSettings(base_exposure_s=0.1, ratio=10, max_frames=8)))
    np.testing.assert_allclose(hdr.radiance, 1e6, rtol=1e-4)
