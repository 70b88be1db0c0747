"""Capture into sessions against the virtual LED controller: units, resume, cancel, faults."""

from __future__ import annotations

import errno
import json
import os
import threading
import time

import numpy as np
import pytest

from pipeline.acquisition.capture import CaptureToken, run_capture
from pipeline.acquisition.samples import builtin_sample
from pipeline.acquisition.session import Session
from pipeline.acquisition.virtual_camera import VirtualCamera
from pipeline.device import LedControllerClient, start_virtual_controller
from pipeline.errors import CancelledError, DeviceError, FileFormatError, LumistageError


def _patterns(rig, n=8, seed=0):
    """Small test patterns (uint8, as a model exports): random, plus all-on."""
    rng = np.random.default_rng(seed)
    p = rng.integers(0, 256, (n, rig.num_leds)).astype(np.uint8)
    p[0] = 255
    return p


@pytest.fixture(scope="module")
def sample():
    return builtin_sample("brushed-metal", 64)


class Rigged:
    def __init__(self, rig, sample, **camera):
        self.handle = start_virtual_controller(rig)
        self.client = LedControllerClient.open(self.handle.url, timeout=0.3, retries=1)
        self.camera = VirtualCamera(rig, sample, self.handle.controller.led_state, binning=8, **camera)

    def close(self):
        self.client.close()
        self.handle.stop()


@pytest.fixture
def rigged(mini_rig, sample):
    r = Rigged(mini_rig, sample)
    yield r
    r.close()


def _new_session(folder, rig, cam, sample=None, patterns=None):
    return Session.create(folder, rig=rig, kind="patterns", camera=cam.describe(), camera_model=cam.model,
                          patterns=_patterns(rig) if patterns is None else patterns,
                          model={"name": "test", "sha256": "0" * 64}, ground_truth=sample)


def _records(session):
    images = Session.open(session.folder).manifest["images"]
    return {r["index"]: (r["sha256"], r["timestamp_utc"]) for r in images}


def test_capture_writes_lumitexel_units_and_a_verifiable_manifest(tmp_path, mini_rig, sample, rigged):
    session = _new_session(tmp_path / "s", mini_rig, rigged.camera, sample)
    events = list(run_capture(session, rigged.camera, rigged.client))
    assert events[-1].stage == "done" and events[-1].done == 8
    again = Session.open(tmp_path / "s")
    assert again.complete and again.verify() == []
    _, valid = again.pixel_positions()
    pats = again.patterns()
    np.testing.assert_array_equal(pats, _patterns(mini_rig))
    for k in range(8):
        img = again.image(k)
        ref = rigged.camera.radiance(pats[k] / 255.0)
        rel = np.abs(img - ref)[valid] / np.maximum(ref[valid], 1e-3)
        assert np.median(rel) < 0.02, k
        assert again.flags(k).shape == img.shape
    doc = json.loads((tmp_path / "s" / "manifest.json").read_text())
    assert doc["format"] == "lumistage-session" and doc["version"] == 1
    assert all(len(r["exposures_s"]) >= 2 for r in doc["images"])
    gt = again.ground_truth_maps()
    np.testing.assert_allclose(gt.rho_s, sample.rho_s)
    assert not (tmp_path / "s" / "capture.lock").exists()
    assert not rigged.handle.controller.led_state().any()  # LEDs off at the end


def test_cancel_then_resume_keeps_finished_images(tmp_path, mini_rig, rigged):
    session = _new_session(tmp_path / "s", mini_rig, rigged.camera)
    token = CaptureToken()
    with pytest.raises(CancelledError):
        for ev in run_capture(session, rigged.camera, rigged.client, token=token):
            if ev.stage == "image" and ev.done == 3:
                token.cancel()
    before = _records(session)
    assert sorted(before) == [0, 1, 2]
    session = Session.open(tmp_path / "s")
    list(run_capture(session, rigged.camera, rigged.client))
    after = _records(session)
    assert sorted(after) == list(range(8))
    assert all(after[k] == before[k] for k in before)  # not redone


def test_pause_blocks_between_images(tmp_path, mini_rig, rigged):
    session = _new_session(tmp_path / "s", mini_rig, rigged.camera)
    token = CaptureToken()
    seen = []

    def work():
        for ev in run_capture(session, rigged.camera, rigged.client, token=token):
            seen.append(ev)
            if ev.stage == "image" and ev.done == 2:
                token.pause()

    thread = threading.Thread(target=work)
    thread.start()
    deadline = time.monotonic() + 20
    while not token.paused and time.monotonic() < deadline:
        time.sleep(0.01)
    time.sleep(0.4)
    assert token.paused and sum(e.stage == "image" for e in seen) == 2
    token.resume()
    thread.join(30)
    assert seen[-1].stage == "done"


def test_device_that_stops_answering_mid_capture(tmp_path, mini_rig, sample):
    first = Rigged(mini_rig, sample)
    try:
        session = _new_session(tmp_path / "s", mini_rig, first.camera)
        with pytest.raises(DeviceError, match="--resume") as err:
            for ev in run_capture(session, first.camera, first.client):
                if ev.stage == "image" and ev.done == 3:
                    first.handle.controller.faults.silent = True
        assert "3 of 8 images" in str(err.value)
    finally:
        first.close()
    before = _records(session)
    assert Session.open(tmp_path / "s").verify() == []
    second = Rigged(mini_rig, sample)  # the device is back (power-cycled: patterns are gone)
    try:
        session = Session.open(tmp_path / "s")
        list(run_capture(session, second.camera, second.client))
    finally:
        second.close()
    after = _records(session)
    assert session.complete and all(after[k] == before[k] for k in before)


def test_camera_timeout_stops_cleanly_and_resumes(tmp_path, mini_rig, sample):
    flaky = Rigged(mini_rig, sample, timeout_after=25)  # metering, darks and brackets: ~40 frames
    try:
        session = _new_session(tmp_path / "s", mini_rig, flaky.camera)
        with pytest.raises(DeviceError, match="timed out"):
            list(run_capture(session, flaky.camera, flaky.client))
        done = Session.open(tmp_path / "s").completed()
        assert 0 < len(done) < 8
        flaky.camera._timeout_after = None
        list(run_capture(Session.open(tmp_path / "s"), flaky.camera, flaky.client))
        assert Session.open(tmp_path / "s").complete
    finally:
        flaky.close()


def test_full_disk_loses_nothing_and_resumes(tmp_path, mini_rig, rigged, monkeypatch):
    import pipeline.exr as exr

    session = _new_session(tmp_path / "s", mini_rig, rigged.camera)
    real = exr.write_exr
    calls = {"n": 0}

    def full_after_six(path, image, attributes=None):
        calls["n"] += "images" in path.parts  # the dark frames (darks/) are written first
        if calls["n"] > 6:  # 3 images (EXR + flags each) fit, then the disk is full
            tmp = path.with_name(f".{path.name}.partial.tmp")
            tmp.write_bytes(b"half an image")
            raise OSError(errno.ENOSPC, "No space left on device", str(tmp))
        real(path, image, attributes)

    monkeypatch.setattr(exr, "write_exr", full_after_six)
    with pytest.raises(LumistageError, match=r"disk is full.*3 images already written are intact"):
        list(run_capture(session, rigged.camera, rigged.client))
    monkeypatch.setattr(exr, "write_exr", real)
    reopened = Session.open(tmp_path / "s")
    assert reopened.completed() == [0, 1, 2] and reopened.verify() == []
    list(run_capture(reopened, rigged.camera, rigged.client))
    assert Session.open(tmp_path / "s").complete
    assert not list((tmp_path / "s" / "images").glob(".*.tmp"))


def test_changed_file_is_detected_and_retaken(tmp_path, mini_rig, rigged):
    session = _new_session(tmp_path / "s", mini_rig, rigged.camera)
    list(run_capture(session, rigged.camera, rigged.client))
    path = tmp_path / "s" / "images" / "0004.exr"
    path.write_bytes(path.read_bytes()[:-20])
    session = Session.open(tmp_path / "s")
    events = list(run_capture(session, rigged.camera, rigged.client))
    assert any("image 4" in e.message and e.stage == "verify" for e in events)
    assert Session.open(tmp_path / "s").verify(repair=False) == []


def test_olat_images_are_single_led_lumitexel_entries(tmp_path, mini_rig, rigged):
    session = Session.create(tmp_path / "o", rig=mini_rig, kind="olat", camera=rigged.camera.describe(),
                             camera_model=rigged.camera.model)
    assert session.num_images == mini_rig.num_leds
    token = CaptureToken()
    with pytest.raises(CancelledError):
        for ev in run_capture(session, rigged.camera, rigged.client, token=token):
            if ev.stage == "image" and ev.done == 4:
                token.cancel()
    _, valid = session.pixel_positions()
    for k in range(4):
        state = np.zeros(mini_rig.num_leds)
        state[k] = 1.0
        ref = rigged.camera.radiance(state)
        img = session.image(k)
        bright = valid & (ref[..., 0] > np.percentile(ref[..., 0][valid], 50))
        assert np.median(np.abs(img - ref)[bright] / ref[bright]) < 0.05
    assert session.olat_rig().hash == mini_rig.hash


def test_olat_over_kang2018_gt_maps_to_the_full_rig(full_rig, gt_rig):
    from pipeline.acquisition.session import olat_led_indices

    idx = olat_led_indices(full_rig, gt_rig)
    assert idx.size == 2560 and len(set(idx.tolist())) == 2560
    np.testing.assert_allclose(full_rig.positions[idx], gt_rig.positions)


def test_a_live_writer_holds_the_session(tmp_path, mini_rig, rigged):
    session = _new_session(tmp_path / "s", mini_rig, rigged.camera)
    (tmp_path / "s" / "capture.lock").write_text(f"{os.getppid()}\n")
    with pytest.raises(LumistageError, match="still writing"):
        list(run_capture(session, rigged.camera, rigged.client))
    (tmp_path / "s" / "capture.lock").write_text("999999999\n")  # a dead owner's lock is taken over
    list(run_capture(session, rigged.camera, rigged.client))


def test_bad_manifests_name_the_field(tmp_path, mini_rig, rigged):
    _new_session(tmp_path / "s", mini_rig, rigged.camera)
    path = tmp_path / "s" / "manifest.json"
    doc = json.loads(path.read_text())
    with pytest.raises(LumistageError, match="already holds a session"):
        _new_session(tmp_path / "s", mini_rig, rigged.camera)
    with pytest.raises(LumistageError, match="pixel-to-plane model"):
        Session.create(tmp_path / "t", rig=mini_rig, kind="olat", camera={}, camera_model=None)
    for change, field in (({"version": 9}, "version"), ({"kind": "movie"}, "kind"),
                          ({"images": [{"index": 99}]}, "images")):
        path.write_text(json.dumps({**doc, **change}))
        with pytest.raises(FileFormatError, match=field):
            Session.open(tmp_path / "s")
    path.write_text("{ not json")
    with pytest.raises(FileFormatError, match=r"manifest\.json: line 1"):
        Session.open(tmp_path / "s")


def test_manifest_rewrites_encode_each_image_record_once(monkeypatch) -> None:
    """A capture rewrites its manifest after every image; encoding all records each time
    made long (OLAT) captures quadratic. The text is the same JSON document either way."""
    import json

    from pipeline.acquisition import session as session_module

    rec = {"index": 0, "file": "images/0000.exr", "sha256": "ab" * 32, "exposures_s": [0.5, 0.0625]}
    doc = {"format": "lumistage-session", "olat": {"device_leds": [1, 2]},
           "images": [dict(rec, index=i) for i in range(50)]}
    cache: dict = {}
    assert json.loads(session_module.manifest_text(doc, cache)) == doc
    calls = []
    real_dumps = json.dumps
    monkeypatch.setattr(session_module.json, "dumps",
                        lambda obj, **kw: calls.append(obj) or real_dumps(obj, **kw))
    doc["images"].append(dict(rec, index=50))
    doc["images"][3] = dict(rec, index=3, sha256="cd" * 32)
    text = session_module.manifest_text(doc, cache)
    monkeypatch.undo()
    assert json.loads(text) == doc
    encoded_records = [c for c in calls if isinstance(c, dict) and "sha256" in c]
    assert [r["index"] for r in encoded_records] == [3, 50]  # only the new and the changed record


def test_highlights_saturated_at_the_shortest_exposure_are_reported(tmp_path, mini_rig, sample, rigged):
    """A bracket that cannot go short enough leaves pixels saturated in every frame: each image
    and the end of the capture say so, with what to do; a capture that clips nothing does not."""
    from pipeline.acquisition.capture import CaptureOptions
    from pipeline.acquisition.clipping import clipped_note
    from pipeline.acquisition.hdr import BracketSettings

    fine = list(run_capture(_new_session(tmp_path / "fine", mini_rig, rigged.camera, sample),
                            rigged.camera, rigged.client))
    assert fine[-1].message == f"session complete: {tmp_path / 'fine'}"
    assert clipped_note(Session.open(tmp_path / "fine"), 1) is None
    one_long_frame = BracketSettings(base_exposure_s=0.5, min_frames=1, max_frames=1)
    events = list(run_capture(_new_session(tmp_path / "clipped", mini_rig, rigged.camera, sample),
                              rigged.camera, rigged.client, bracket=one_long_frame,
                              options=CaptureOptions(meter="once", aperture="fixed")))  # auto: f/32
    images = [e for e in events if e.stage == "image"]
    assert len(images) == 8 and all("sample pixels saturated even at 500 ms" in e.message for e in images)
    done = events[-1]
    assert done.stage == "done" and "highlights clipped: 8 of 8 images" in done.message
    assert "stop the lens down" in done.message and "one PWM period" not in done.message
    records = Session.open(tmp_path / "clipped").records()
    assert all(r.saturated_pixels > 0 for r in records.values())
