"""LED timing (issue 15): wiring order, INFO's PWM and settle time, and the capture's rules.

The virtual camera integrates the PWM over each row's exposure window: these tests show
banding and flicker when an exposure is not a whole number of periods, a stale pattern
when a frame opens before the settle time, and neither when capture keeps the rules."""

from __future__ import annotations

import copy
import json

import numpy as np
import pytest

from pipeline.acquisition.capture import CaptureOptions, run_capture
from pipeline.acquisition.samples import builtin_sample
from pipeline.acquisition.sensor_model import LedTiming, row_duties
from pipeline.acquisition.session import Session
from pipeline.acquisition.setup import CameraSpec, open_capture_rig
from pipeline.acquisition.virtual_camera import SensorNoise, VirtualCamera
from pipeline.device import LedControllerClient, start_virtual_controller
from pipeline.device import protocol as p
from pipeline.device.server import serve_controller
from pipeline.device.virtual import VirtualLedController
from pipeline.errors import FileFormatError
from pipeline.physics.rig import load_rig, rig_from_dict


@pytest.fixture(scope="module")
def sample():
    return builtin_sample("brushed-metal", 32)


def _rig_with_channels(rig, channels):
    raw = copy.deepcopy(rig.source)
    raw["controller_channels"] = channels
    return rig_from_dict(raw, "wired.json")


def test_controller_channels_must_be_a_permutation_of_the_right_size(mini_rig):
    c = mini_rig.num_leds
    perm = np.random.default_rng(1).permutation(c).tolist()
    wired = _rig_with_channels(mini_rig, perm)
    assert wired.channels is not None and wired.hash != mini_rig.hash
    values = np.arange(c)
    np.testing.assert_array_equal(wired.from_channels(wired.to_channels(values)), values)
    assert wired.to_channels(values)[perm[5]] == 5  # LED 5 is wired to channel perm[5]
    with pytest.raises(FileFormatError, match=r"wired.json: controller_channels: must be a list of 640"):
        _rig_with_channels(mini_rig, perm[:-1])
    dup = perm.copy()
    dup[7] = dup[3]
    with pytest.raises(FileFormatError, match=r"permutation of 0..639: channel \d+ is given to LEDs 3 and 7"):
        _rig_with_channels(mini_rig, dup)
    with pytest.raises(FileFormatError, match=r"controller_channels\[2\]: must be a channel number"):
        _rig_with_channels(mini_rig, [*perm[:2], c, *perm[3:]])
    assert load_rig("mini").channels is None  # version-1 files without the field load as before


def test_a_wired_rig_captures_the_same_images_as_the_straight_one(tmp_path, mini_rig, sample):
    """Patterns go out in channel order and the camera sees the LEDs in lumitexel order, so a
    capture through a scrambled wiring photographs exactly what the patterns say."""
    wired = _rig_with_channels(mini_rig, np.random.default_rng(2).permutation(mini_rig.num_leds).tolist())
    pats = np.random.default_rng(0).integers(0, 256, (3, mini_rig.num_leds)).astype(np.uint8)
    images = []
    for name, rig in (("straight", mini_rig), ("wired", wired)):
        crig = open_capture_rig(rig, "virtual", CameraSpec("virtual"), binning=8, sample_maps=sample,
                                noise=SensorNoise(enabled=False))
        try:
            cam = crig.camera
            s = Session.create(tmp_path / name, rig=rig, kind="patterns", camera=cam.describe(),
                               camera_model=cam.model, patterns=pats, model={"name": "t"})
            list(run_capture(s, cam, crig.controller, options=CaptureOptions(meter="once")))
            images.append(np.stack([Session.open(tmp_path / name).image(k) for k in range(3)]))
            expected = np.stack([cam.radiance(q / 255.0) for q in pats])
        finally:
            crig.close()
        np.testing.assert_allclose(images[-1], expected, rtol=2e-3, atol=1e-6)


def test_info_reports_pwm_and_settle_and_an_older_device_gets_the_defaults(mini_rig):
    with start_virtual_controller(mini_rig) as handle, LedControllerClient.open(handle.url) as client:
        info = client.info()
    assert info.timing_reported and info.pwm_hz == 4000 and info.settle_s == pytest.approx(0.001)
    old = VirtualLedController(mini_rig.num_leds, settle_s=None)  # a firmware without the fields
    with serve_controller(old) as handle, LedControllerClient.open(handle.url) as client:
        info = client.info()
    assert not info.timing_reported
    assert (info.pwm_hz, info.settle_s) == (p.DEFAULT_PWM_HZ, p.DEFAULT_SETTLE_S)


def test_row_duties_are_exact_for_whole_periods_and_band_otherwise():
    duty = np.array([0.0, 0.3, 0.5, 1.0])
    timing = LedTiming(pwm_hz=1000.0, settle_s=0.0)
    for phase in (0.0, 0.00037, 0.00091):
        whole = row_duties(duty, duty, 1.0, 0.007, timing, phase, 50, 1e-5)
        np.testing.assert_allclose(whole, np.broadcast_to(duty, whole.shape), atol=1e-12)
    broken = row_duties(duty, duty, 1.0, 0.0025, timing, 0.0002, 50, 1e-5)  # 2.5 periods
    assert np.ptp(broken[:, 2]) > 0.01  # the rows of one frame differ: banding
    # LEDs fully off or fully on do not flicker
    np.testing.assert_allclose(broken[:, [0, 3]], np.broadcast_to(duty[[0, 3]], (50, 2)), atol=1e-12)


def _timed_camera(mini_rig, sample, settle_s=0.0):
    controller = VirtualLedController(mini_rig.num_leds, pwm_hz=1000, settle_s=settle_s)
    handle = serve_controller(controller)
    client = LedControllerClient.open(handle.url)
    cam = VirtualCamera(mini_rig, sample, controller.led_state, binning=4, noise=SensorNoise(enabled=False),
                        led_timing=LedTiming(1000.0, settle_s), led_timeline=controller.led_timeline,
                        line_time_s=2e-5)
    return handle, client, cam


def test_an_exposure_of_whole_pwm_periods_sees_no_banding_and_no_flicker(mini_rig, sample):
    handle, client, cam = _timed_camera(mini_rig, sample)
    try:
        pattern = np.full(mini_rig.num_leds, 128, np.uint8)
        client.upload_and_verify(pattern[None])
        client.show(0)
        ideal = cam.radiance(pattern / 255.0) * cam.counts_per_unit_s
        seen = ideal > 1e-3 * ideal.max()
        for exposure, banded in ((0.004, False), (0.0045, True)):
            frames = [cam.capture(exposure) / exposure for _ in range(4)]
            ratio = [np.median(f[seen] / ideal[seen]) for f in frames]
            lit_rows = np.flatnonzero(seen.all(axis=-1).any(axis=1))
            rows = np.array([np.median(frames[0][r][seen[r]] / ideal[r][seen[r]]) for r in lit_rows])
            if banded:
                assert np.ptp(rows) > 0.02 or np.ptp(ratio) > 0.02  # rows differ, frames differ
            else:
                assert np.ptp(rows) < 2e-3 and np.ptp(ratio) < 2e-3
                assert ratio[0] == pytest.approx(1.0, abs=2e-3)
    finally:
        client.close()
        handle.stop()


def test_a_settled_frame_of_whole_periods_skips_the_row_integrals_and_sees_the_same(mini_rig, sample,
                                                                                    monkeypatch):
    """The shortcut is row_duties' closed form: the frame is the pattern's radiance, as the per-row
    integrals give it, and the integrals still run where they matter (a part period, or before
    the settle)."""
    from pipeline.acquisition import virtual_camera
    from pipeline.acquisition.sensor_model import is_whole_periods

    assert is_whole_periods(0.004, LedTiming(1000.0)) and not is_whole_periods(0.0045, LedTiming(1000.0))
    assert not is_whole_periods(0.0004, LedTiming(1000.0))  # under one period
    handle, client, cam = _timed_camera(mini_rig, sample, settle_s=0.0)
    calls = []

    def counted(*args, **kwargs):
        calls.append(args[3])  # the exposure
        return row_duties(*args, **kwargs)

    monkeypatch.setattr(virtual_camera, "row_duties", counted)
    try:
        pattern = np.random.default_rng(4).integers(0, 256, mini_rig.num_leds).astype(np.uint8)
        client.upload_and_verify(pattern[None])
        client.show(0)
        quick = cam._timed_radiance(0.004)
        assert calls == []
        np.testing.assert_array_equal(quick, cam.radiance(pattern / 255.0))
        # what the integrals would have said for that frame, at any PWM phase: the pattern itself
        duty = pattern / 255.0
        for phase in (0.0, 0.00037, 0.00091):
            rows = row_duties(duty, duty, 0.0, 0.004, cam.led_timing, phase, cam.height, cam.line_time_s)
            np.testing.assert_allclose(rows, np.broadcast_to(duty, rows.shape), rtol=0, atol=1e-9)
        cam.led_timing = LedTiming(1000.0, settle_s=1e6)  # not settled: the integrals decide
        assert not np.array_equal(cam._timed_radiance(0.004), quick)  # the previous (dark) pattern
        cam.led_timing = LedTiming(1000.0, settle_s=0.0)
        cam._timed_radiance(0.0045)  # a part period: banding
        assert calls == [0.004, 0.0045]
    finally:
        client.close()
        handle.stop()


@pytest.mark.parametrize("keep_rules", [True, False])
def test_capture_waits_for_the_settle_time_and_keeps_whole_periods(tmp_path, mini_rig, sample, keep_rules):
    """A 60 ms settle time: a capture that waits for it and exposes whole periods records each
    pattern to within rounding; one that does neither sees the previous pattern and the PWM."""
    handle, client, cam = _timed_camera(mini_rig, sample, settle_s=0.06)
    try:
        rng = np.random.default_rng(3)
        pats = rng.integers(0, 256, (4, mini_rig.num_leds)).astype(np.uint8)
        pats[::2] = 255 - pats[::2] // 4  # alternate bright and dim: the previous pattern shows
        s = Session.create(tmp_path / "s", rig=mini_rig, kind="patterns", camera=cam.describe(),
                           camera_model=cam.model, patterns=pats, model={"name": "t"})
        options = CaptureOptions(pwm_sync=keep_rules, settle=keep_rules, meter="once", dark_frames=False)
        list(run_capture(s, cam, client, options=options))
        s = Session.open(tmp_path / "s")
        _, valid = s.pixel_positions()
        errors = []
        for k in range(4):
            ref = cam.radiance(pats[k] / 255.0)
            errors.append(np.median(np.abs(s.image(k) - ref)[valid] / np.maximum(ref[valid], 1e-6)))
        manifest = json.loads((tmp_path / "s" / "manifest.json").read_text())
        assert manifest["timing"]["pwm_hz"] == 1000 and manifest["timing"]["settle_s"] == pytest.approx(0.06)
        times = [t for r in manifest["images"] for t in r["exposures_s"]]
        whole = np.allclose(np.array(times) * 1000, np.round(np.array(times) * 1000), atol=1e-6)
        if keep_rules:
            assert whole and max(errors) < 2e-3, errors
        else:
            assert max(errors) > 0.02, errors
    finally:
        client.close()
        handle.stop()


def test_metered_exposures_land_on_a_short_ladder_of_whole_periods():
    from pipeline.acquisition.hdr import ladder_periods, whole_periods

    ns = (1, 2, 3, 5, 7, 11, 13, 23, 25, 100)
    assert [ladder_periods(n) for n in ns] == [1, 2, 3, 4, 6, 8, 12, 16, 24, 96]
    assert len({ladder_periods(n) for n in range(1, 100_000)}) == 33  # few exposure times: few dark frames
    assert whole_periods(0.00061, 0.00025) == pytest.approx(0.0005)
    assert whole_periods(0.00001, 0.00025) == pytest.approx(0.00025)  # never below one period
