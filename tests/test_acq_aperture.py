"""The lens stop: the virtual camera's aperture, and capture stopping it down so nothing clips."""

from __future__ import annotations

import time

import numpy as np
import pytest
from test_acq_capture import Rigged  # the virtual controller and a camera binned 8 on it

from pipeline.acquisition.aperture import choose_aperture, floor_exposure
from pipeline.acquisition.capture import CaptureOptions, CaptureToken, run_capture
from pipeline.acquisition.samples import builtin_sample
from pipeline.acquisition.session import Session
from pipeline.acquisition.virtual_camera import F_STOPS, SensorNoise, VirtualCamera
from pipeline.errors import CancelledError, LumistageError

HOT_GAIN = 24.0  # at f/4 the all-on pattern saturates the sample at one PWM period; at f/22 nothing does


@pytest.fixture(scope="module")
def sample():
    return builtin_sample("glossy-checker", 64)


@pytest.fixture
def rigs(mini_rig, sample):
    opened = []

    def make(**camera):
        opened.append(Rigged(mini_rig, sample, **camera))
        return opened[-1]
    yield make
    for r in opened:
        r.close()


def _patterns(rig, n=6, seed=0):
    rng = np.random.default_rng(seed)
    p = rng.integers(0, 256, (n, rig.num_leds)).astype(np.uint8)
    p[0] = 255
    p[1] = 0
    p[1, :8] = 40  # a dim pattern: it never clips
    return p


def _session(folder, rig, cam, sample):
    return Session.create(folder, rig=rig, kind="patterns", camera=cam.describe(), camera_model=cam.model,
                          patterns=_patterns(rig), model={"name": "test", "sha256": "0" * 64},
                          ground_truth=sample)


def _radiance(folder, index):
    return Session.open(folder).image(index)


def test_each_full_stop_halves_the_light_and_the_units_follow(mini_rig, sample):
    state = np.full(mini_rig.num_leds, 0.5, np.float32)
    cam = VirtualCamera(mini_rig, sample, lambda: state, binning=8, noise=SensorNoise(enabled=False))
    wide = cam.capture(1e-4)
    wide_units = cam.counts_per_unit_s
    cam.set_f_number(11.0)  # three stops down
    assert cam.f_number == 11.0 and cam.describe()["f_number"] == 11.0
    assert cam.counts_per_unit_s == pytest.approx(wide_units / 8)
    np.testing.assert_allclose(cam.capture(1e-4), wide / 8, rtol=1e-5, atol=1e-3)
    with pytest.raises(LumistageError, match=r"no stop f/6.*f/4, f/5\.6, f/8"):
        cam.set_f_number(6.0)
    with pytest.raises(LumistageError, match=r"no stop f/2\.8"):
        VirtualCamera(mini_rig, sample, lambda: state, binning=8, f_number=2.8)


def test_a_hot_capture_is_stopped_down_until_nothing_clips_and_keeps_its_units(tmp_path, mini_rig, sample,
                                                                               rigs):
    """With a gain that clips the bright patterns at one PWM period, capture stops the lens down
    before the first image; every image then has all its measurements, in the same lumitexel
    units as a capture that never needed to (the same sample at gain 1, f/4, fixed). The camera
    was left at f/32 (as the studio keeps its camera between sessions): auto opens it first."""
    hot = rigs(gain=HOT_GAIN, f_number=32.0)
    session = _session(tmp_path / "hot", mini_rig, hot.camera, sample)
    events = list(run_capture(session, hot.camera, hot.client))
    [aperture] = [e for e in events if e.stage == "aperture"]
    stop = Session.open(tmp_path / "hot").manifest["aperture"]
    assert stop["mode"] == "auto" and stop["start_f_number"] == 4.0 and stop["clipped_images"] == 0
    assert 4.0 < stop["f_number"] < 32.0 and hot.camera.f_number == stop["f_number"]
    assert f"aperture f/{stop['f_number']:g}, stopped down from f/4" in aperture.message
    assert stop["floor_s"] == pytest.approx(1 / 4000)
    records = Session.open(tmp_path / "hot").records()
    assert all(r.saturated_pixels == 0 for r in records.values())
    assert "highlights clipped" not in events[-1].message

    plain = rigs()
    list(run_capture(_session(tmp_path / "plain", mini_rig, plain.camera, sample), plain.camera, plain.client,
                     options=CaptureOptions(aperture="fixed")))
    valid = Session.open(tmp_path / "plain").pixel_positions()[1]
    for index in (0, 2):
        a, b = _radiance(tmp_path / "hot", index)[valid], _radiance(tmp_path / "plain", index)[valid]
        lit = b > np.percentile(b, 50)
        assert np.median(a[lit] / b[lit]) == pytest.approx(1.0, abs=0.02)


def test_a_fixed_stop_is_kept_and_the_clipping_reported(tmp_path, mini_rig, sample, rigs):
    hot = rigs(gain=HOT_GAIN)
    events = list(run_capture(_session(tmp_path / "s", mini_rig, hot.camera, sample), hot.camera, hot.client,
                              options=CaptureOptions(aperture="fixed")))
    assert not [e for e in events if e.stage == "aperture"]
    assert Session.open(tmp_path / "s").manifest["aperture"] == {"f_number": 4.0, "mode": "fixed"}
    assert "highlights clipped" in events[-1].message


def test_a_resumed_capture_sets_the_recorded_stop_again(tmp_path, mini_rig, sample, rigs):
    """A new camera opens wide; the resume sets the stop the session began with, so the images
    taken after it match those taken before (and no second stop-down is searched)."""
    first = rigs(gain=HOT_GAIN)
    token = CaptureToken()
    session = _session(tmp_path / "s", mini_rig, first.camera, sample)
    with pytest.raises(CancelledError):
        for ev in run_capture(session, first.camera, first.client, token=token):
            if ev.stage == "image" and ev.done == 3:
                token.cancel()
    stop = Session.open(tmp_path / "s").manifest["aperture"]["f_number"]
    second = rigs(gain=HOT_GAIN, seed=5)
    assert second.camera.f_number == F_STOPS[0]
    events = list(run_capture(Session.open(tmp_path / "s"), second.camera, second.client))
    assert second.camera.f_number == stop and not [e for e in events if e.stage == "aperture"]
    done = Session.open(tmp_path / "s")
    assert done.complete and all(r.saturated_pixels == 0 for r in done.records().values())


def test_the_smallest_stop_that_still_clips_says_what_else_to_do(mini_rig, sample):
    state = np.full(mini_rig.num_leds, 1.0, np.float32)
    cam = VirtualCamera(mini_rig, sample, lambda: state, binning=8, gain=4000.0)
    valid = np.ones((cam.height, cam.width), bool)
    shown = []
    choice = choose_aperture(cam, shown.append, range(3), valid, 1 / 4000, 0.97 * 4095)
    assert choice.f_number == F_STOPS[-1] == cam.f_number and choice.clipped_images == 3
    assert "the lens' smallest stop" in choice.message() and "neutral-density" in choice.message()
    # each stop re-checks only the images that still clipped: 3 at each of the 7 stops
    assert shown == [0, 1, 2] * len(F_STOPS)
    assert floor_exposure(cam, None) == cam.min_exposure_s


def test_an_olat_session_keeps_the_stop_it_was_given(tmp_path, mini_rig, sample, rigs):
    import json

    from pipeline.physics.rig import rig_from_dict

    src = json.loads(json.dumps(mini_rig.source))
    top = next(b for b in src["boards"] if b["name"] == "top")  # every fourth LED of the top board
    top.update(columns=top["columns"] // 4, rows=top["rows"] // 4, pitch=[4 * p for p in top["pitch"]])
    src.update(name="mini-top", boards=[top])
    olat_rig = rig_from_dict(src, "mini-top")
    hot = rigs(gain=HOT_GAIN, f_number=8.0)
    session = Session.create(tmp_path / "o", rig=mini_rig, kind="olat", olat_rig=olat_rig,
                             camera=hot.camera.describe(), camera_model=hot.camera.model)
    events = list(run_capture(session, hot.camera, hot.client))
    assert not [e for e in events if e.stage == "aperture"]
    assert Session.open(tmp_path / "o").manifest["aperture"] == {"f_number": 8.0, "mode": "fixed"}


def test_a_cancel_during_the_stop_check_leaves_a_session_to_resume(tmp_path, mini_rig, sample, rigs):
    hot = rigs(gain=HOT_GAIN)
    token = CaptureToken()
    session = _session(tmp_path / "s", mini_rig, hot.camera, sample)
    events = run_capture(session, hot.camera, hot.client, token=token)
    assert next(events).stage == "upload"
    token.cancel()  # honoured at the check's first frame
    with pytest.raises(CancelledError):
        next(events)
    assert "aperture" not in Session.open(tmp_path / "s").manifest
    done = list(run_capture(Session.open(tmp_path / "s"), hot.camera, hot.client))
    assert [e.stage for e in done].count("aperture") == 1 and Session.open(tmp_path / "s").complete


@pytest.mark.parametrize("entry, message", [
    ({"mode": "auto"}, "aperture: {'mode': 'auto'} has no readable f_number"),
    ({"f_number": 6.0, "mode": "fixed"}, "records its images at f/6, which this camera cannot set")])
def test_a_resume_with_a_bad_stop_record_says_what_is_wrong_and_keeps_the_images(tmp_path, mini_rig, sample,
                                                                                  rigs, entry, message):
    import json
    import re

    first = rigs(gain=HOT_GAIN)
    token = CaptureToken()
    with pytest.raises(CancelledError):
        for ev in run_capture(_session(tmp_path / "s", mini_rig, first.camera, sample), first.camera,
                              first.client, token=token):
            if ev.stage == "image":
                token.cancel()
    manifest = tmp_path / "s" / "manifest.json"
    doc = json.loads(manifest.read_text())
    doc["aperture"] = entry
    manifest.write_text(json.dumps(doc))
    with pytest.raises(LumistageError, match=f"manifest.json.*{re.escape(message)}"):
        list(run_capture(Session.open(tmp_path / "s"), first.camera, first.client))
    assert len(Session.open(tmp_path / "s").completed()) == 1


def test_a_fixed_bracket_is_checked_at_its_own_shortest_frame(tmp_path, mini_rig, sample, rigs):
    """A bracket from the user's exposure ends at base / ratio^(frames - 1): the stop is chosen so
    that nothing clips there, which may be well above the one-period floor."""
    from pipeline.acquisition.aperture import shortest_bracket_exposure
    from pipeline.acquisition.hdr import BracketSettings

    hot = rigs(gain=HOT_GAIN)
    long_base, short_base = (BracketSettings(base_exposure_s=s, ratio=8.0, max_frames=3)
                             for s in (0.512, 0.001))
    assert shortest_bracket_exposure(hot.camera, 1 / 4000, long_base) == pytest.approx(0.008)
    assert shortest_bracket_exposure(hot.camera, 1 / 4000, short_base) == pytest.approx(1 / 4000)
    assert shortest_bracket_exposure(hot.camera, 1 / 4000, long_base, max_frames=2) == pytest.approx(0.064)
    bracket = BracketSettings(base_exposure_s=0.008, min_frames=1, max_frames=2)  # frames 8 and 1 ms
    list(run_capture(_session(tmp_path / "s", mini_rig, hot.camera, sample), hot.camera, hot.client,
                     bracket=bracket, options=CaptureOptions(meter="once")))
    done = Session.open(tmp_path / "s")
    stop = done.manifest["aperture"]
    assert stop["floor_s"] == pytest.approx(0.001)
    at_the_floor = choose_aperture(hot.camera, lambda i: hot.client.show(i), range(6),
                                   done.pixel_positions()[1], 1 / 4000, 0.97 * 4095)
    assert stop["f_number"] > at_the_floor.f_number  # 1 ms takes more light than 0.25 ms
    assert stop["clipped_images"] == 0 and all(r.saturated_pixels == 0 for r in done.records().values())


def test_a_metered_studio_preview_stops_down_as_the_capture_would(mini_rig, sample, rigs):
    """The studio's Capture preview (``preview_job``, metered) chooses the stop the capture would for
    the pattern it shows, so it shows the highlight unclipped; unmetered, it keeps the lens as it is."""
    pytest.importorskip("PySide6")
    from app.studio.panels.capture_panel import preview_job
    from pipeline.acquisition.geometry import pixel_positions

    hot = rigs(gain=HOT_GAIN, f_number=32.0)
    lit = np.full(mini_rig.num_leds, 255, np.uint8)
    frame, exposure_s, stop = preview_job(None, hot.camera, hot.client, lit, 0.01, True,
                                          mini_rig.sample_region)
    assert stop.start_f_number == 4.0 and 4.0 < stop.f_number < 32.0 and stop.clipped_images == 0
    assert hot.camera.f_number == stop.f_number
    _, valid = pixel_positions(hot.camera.model, hot.camera.width, hot.camera.height, mini_rig.sample_region)
    assert exposure_s >= floor_exposure(hot.camera, 1 / 4000)
    assert not np.any(frame[valid] >= 4095 * 0.97)
    # the same pattern one stop wider open clips at the floor: the choice was needed
    hot.camera.set_f_number(F_STOPS[F_STOPS.index(stop.f_number) - 1])
    hot.client.upload_pattern(0, lit)
    hot.client.show(0)
    time.sleep(hot.client.info().settle_s)
    wider = hot.camera.capture(floor_exposure(hot.camera, 1 / 4000))
    hot.client.all_off()
    assert np.any(wider[valid] >= 4095 * 0.97)
    _, _, unmetered = preview_job(None, hot.camera, hot.client, lit, 1e-3, False, mini_rig.sample_region)
    assert unmetered is None
