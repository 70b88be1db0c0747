"""Reconstruction from small virtual sessions: accuracy, OLAT, resume after cancel, bounded memory."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from pipeline.errors import CancelledError, LumistageError

BINNING = 8  # 32 x 25 pixel camera
RESOLUTION = 6  # 6 x 6 texels of 20 mm, each larger than a binned pixel


def _uniform_sample(resolution: int):
    """A sample whose every texel is the same glossy anisotropic material, tilted a little."""
    from pipeline.maps.svbrdf import SvbrdfMaps

    h = w = resolution
    n = np.array([0.15, -0.1, 1.0])
    n /= np.linalg.norm(n)
    t = np.cross([0.0, 1.0, 0.0], n)
    t /= np.linalg.norm(t)
    full = lambda v: np.broadcast_to(np.asarray(v, np.float32), (h, w, *np.shape(v))).copy()  # noqa: E731
    return SvbrdfMaps(full(n), full(t), full(0.25), full(0.12), full([0.5, 0.3, 0.2]), full([0.6, 0.6, 0.6]),
                      extent_mm=(-60.0, -60.0, 60.0, 60.0), metadata={"sample": "uniform-test"})


def _capture(folder: Path, rig, sample, olat_rig=None, model=None):
    from pipeline.acquisition.capture import CaptureOptions, run_capture
    from pipeline.acquisition.geometry import PinholeCamera
    from pipeline.acquisition.session import Session
    from pipeline.acquisition.setup import CameraSpec, model_patterns, open_capture_rig
    from pipeline.demo import snapshot_model

    if olat_rig is None:  # a private copy: the shipped model may be retrained meanwhile
        model = str(snapshot_model(model or "mini-16", folder.parent / "model"))
    crig = open_capture_rig(rig, "virtual", CameraSpec("virtual"), binning=BINNING, seed=3,
                            sample_maps=sample)
    try:
        cam = crig.camera
        common = {"rig": rig, "camera": cam.describe(), "ground_truth": sample,
                  "camera_model": PinholeCamera.from_rig(rig.camera).resized(cam.width, cam.height)}
        if olat_rig is not None:
            session = Session.create(folder, kind="olat", olat_rig=olat_rig, **common)
        else:
            patterns, info = model_patterns(model, rig)
            session = Session.create(folder, kind="patterns", patterns=patterns, model=info, **common)
        # metered once and no dark frames, as these sessions were designed with (both are tested in
        # test_acq_radiometric): this ideal sensor has no black level, so its read noise is clipped
        # at 0 and a dark frame measures that clipped mean, not an offset of the lit pixels
        options = CaptureOptions(meter="once", dark_frames=False)
        for _ in run_capture(session, cam, crig.controller, options=options):
            pass
    finally:
        crig.close()
    return folder


@pytest.fixture(scope="module")
def patterns_session(tmp_path_factory, mini_rig):
    return _capture(tmp_path_factory.mktemp("rec") / "session", mini_rig, _uniform_sample(RESOLUTION))


@pytest.fixture(scope="module")
def plain_maps(patterns_session, tmp_path_factory):
    """One reconstruction of the patterns session, shared by the tests that compare with it."""
    from pipeline.reconstruct import reconstruct_session

    calls = []
    out = reconstruct_session(patterns_session, tmp_path_factory.mktemp("plain") / "maps", chunk_pixels=12,
                              progress=lambda d, t: calls.append((d, t)))
    return out, calls


@pytest.fixture(scope="module")
def top_rig(mini_rig):
    """The mini rig's top board alone: an OLAT rig that is a subset of mini (192 LEDs)."""
    from pipeline.physics.rig import rig_from_dict

    src = json.loads(json.dumps(mini_rig.source))
    src["name"] = "mini-top"
    src["boards"] = [b for b in src["boards"] if b["name"] == "top"]
    return rig_from_dict(src, "mini-top")


def test_texel_pixels_see_their_texels(patterns_session):
    from pipeline.acquisition.session import Session
    from pipeline.reconstruct import texel_grid, texel_pixels

    s = Session.open(patterns_session)
    grid = texel_grid(s)
    assert grid.shape == (RESOLUTION, RESOLUTION) and grid.extent_mm == (-60, -60, 60, 60)
    positions, valid = s.pixel_positions()
    tp, own = texel_pixels(s.camera_model(), grid, valid)
    ok = tp >= 0
    assert ok.mean() > 0.9 and np.array_equal(own, ok)
    seen = positions.reshape(-1, 3)[tp[ok]]
    # the pixel under a texel centre lies within one binned pixel footprint (< 8 mm) of it
    assert np.max(np.linalg.norm(seen - grid.centres()[ok], axis=-1)) < 8.0
    # with the pixels' plane points, a texel takes a pixel that lies inside it where there is one
    tp2, own2 = texel_pixels(s.camera_model(), grid, valid, positions)
    inside = positions.reshape(-1, 3)[tp2[own2]]
    lo, hi = grid.centres()[own2] - 10.0, grid.centres()[own2] + 10.0  # 20 mm texels
    assert own2.mean() > 0.8 and np.all((inside[:, :2] >= lo[:, :2]) & (inside[:, :2] <= hi[:, :2]))


def test_reconstruct_patterns_session(plain_maps):
    from pipeline.maps.svbrdf import load_maps

    out, calls = plain_maps
    maps = load_maps(out)
    gt = _uniform_sample(RESOLUTION)
    assert maps.shape == gt.shape and maps.mask is not None and maps.mask.mean() > 0.9
    assert calls[-1][0] == calls[-1][1] and not (out / ".partial").exists()
    m = maps.mask
    ang = np.degrees(np.arccos(np.clip(np.sum(maps.normal * gt.normal, -1), -1, 1)))[m]
    assert np.median(ang) < 10.0  # a 16-pattern decode is not exact, but the frame is found
    assert np.median(np.abs(maps.rho_d - gt.rho_d)[m]) < 0.15
    assert maps.metadata["session_kind"] == "patterns" and maps.metadata["model"]["sha256"]


def test_reconstruction_writes_confidence_maps_and_replaces_the_old_validation(patterns_session, plain_maps,
                                                                              tmp_path):
    import shutil

    from pipeline.fit.confidence import ANGLE_CAP_DEG
    from pipeline.maps.confidence import load_confidence
    from pipeline.maps.svbrdf import load_maps
    from pipeline.reconstruct import reconstruct_session

    out, _ = plain_maps
    maps = load_maps(out)
    conf = load_confidence(out, maps.shape)
    assert conf is not None and conf.metadata["noise"] == 0.01 and conf.metadata["seconds"] >= 0
    m = maps.mask
    assert np.all(conf.normal_std_deg[~m] == ANGLE_CAP_DEG)
    # a glossy, well-lit material at 1 % noise: its normal is known to a fraction of a degree to a few
    assert 0.01 < np.median(conf.normal_std_deg[m]) < 5.0
    assert 0.001 < np.median(conf.log_alpha_x_std[m]) < 1.0
    # a new run replaces what belonged to the old maps (their validation), keeps a user's notes
    again = Path(shutil.copytree(out, tmp_path / "maps"))
    (again / "validation.json").write_text("{}")
    (again / "notes.txt").write_text("mine")
    reconstruct_session(patterns_session, again, chunk_pixels=64, refine=False)
    assert not (again / "validation.json").exists() and (again / "notes.txt").read_text() == "mine"
    assert load_confidence(again, maps.shape) is not None


def test_refinement_against_the_photographs_beats_the_decoded_fit(patterns_session, plain_maps, tmp_path):
    from pipeline.acquisition.session import Session
    from pipeline.maps.svbrdf import load_maps
    from pipeline.reconstruct import _Plan, reconstruct_session

    refined = load_maps(plain_maps[0])
    decoded = load_maps(reconstruct_session(patterns_session, tmp_path / "decoded", refine=False))
    assert refined.metadata["refinement"] == {"in_measurement_space": True, "noise": 0.01,
                                              "isotropic_test_chi2": 5.991}
    assert decoded.metadata["refinement"] is None
    gt = _uniform_sample(RESOLUTION)
    m = refined.mask & decoded.mask

    def errors(maps):
        ang = np.degrees(np.arccos(np.clip(np.sum(maps.normal * gt.normal, -1), -1, 1)))[m]
        return np.median(ang), np.median(np.abs(maps.alpha_x - gt.alpha_x)[m])

    (ang_r, ax_r), (ang_d, ax_d) = errors(refined), errors(decoded)
    assert ang_r < ang_d and ax_r < ax_d
    # partial results of one setting are never resumed by the other
    s = Session.open(patterns_session)
    prints = {_Plan(s, None, "cpu", refine, noise).fingerprint() for refine, noise in
              ((True, 0.01), (True, 0.02), (False, 0.01))}
    prints.add(_Plan(s, None, "cpu", True, 0.01, isotropic_test=False).fingerprint())
    assert len(prints) == 4


def test_always_anisotropic_fits_every_lobe_anisotropic(patterns_session, plain_maps, tmp_path):
    """``isotropic_test=False`` (``--always-anisotropic``): no texel is taken isotropic, where the
    default takes some of this isotropic sample's; maps.json says which was run."""
    from pipeline.maps.svbrdf import load_maps
    from pipeline.reconstruct import reconstruct_session

    tested = load_maps(plain_maps[0])
    always = load_maps(reconstruct_session(patterns_session, tmp_path / "always", isotropic_test=False))
    assert always.metadata["refinement"]["isotropic_test_chi2"] is None
    m = tested.mask & always.mask
    equal = lambda maps: np.mean(maps.alpha_x[m] == maps.alpha_y[m])  # noqa: E731
    assert equal(tested) > 0.2 and equal(always) < 0.02, (equal(tested), equal(always))


def test_luminance_decode_recovers_colour_from_the_photographs(patterns_session, plain_maps, tmp_path):
    """One decode per pixel: the frame and roughness from the grey lumitexel, the RGB albedos
    from the photographs (with and without the refinement), as accurate as three decodes."""
    from pipeline.acquisition.session import Session
    from pipeline.maps.svbrdf import load_maps
    from pipeline.reconstruct import _Plan, reconstruct_session

    rgb = load_maps(plain_maps[0])
    gt = _uniform_sample(RESOLUTION)
    for refine in (True, False):
        lum = load_maps(reconstruct_session(patterns_session, tmp_path / f"lum-{refine}", decode="luminance",
                                            refine=refine))
        assert lum.metadata["decode"] == "luminance"
        m = rgb.mask & lum.mask
        ang = np.degrees(np.arccos(np.clip(np.sum(lum.normal * gt.normal, -1), -1, 1)))[m]
        assert np.median(ang) < 10.0
        # the colour differs per channel as the sample's does (not a grey copy)
        ratio = np.median(lum.rho_d[m], axis=0) / np.array([0.5, 0.3, 0.2])
        assert np.all(np.abs(ratio / ratio.mean() - 1) < 0.15), ratio
        err_lum = np.median(np.abs(lum.rho_d - gt.rho_d)[m])
        assert err_lum < 0.15
        if refine:
            assert err_lum <= 1.5 * np.median(np.abs(rgb.rho_d - gt.rho_d)[m]) + 0.01
    s = Session.open(patterns_session)
    assert _Plan(s, None, "cpu", decode="luminance").fingerprint() != _Plan(s, None, "cpu").fingerprint()
    with pytest.raises(LumistageError, match="decode mode"):
        _Plan(s, None, "cpu", decode="hsv")


def test_reconstruct_olat_session_is_accurate(tmp_path, mini_rig, top_rig):
    from pipeline.maps.svbrdf import load_maps
    from pipeline.reconstruct import reconstruct_session

    gt = _uniform_sample(3)
    session = _capture(tmp_path / "olat", mini_rig, gt, olat_rig=top_rig)
    maps = load_maps(reconstruct_session(session, tmp_path / "maps"))
    m = maps.mask
    assert maps.metadata["session_kind"] == "olat" and maps.metadata["fit_rig"] == "mini-top" and m.any()
    ang = np.degrees(np.arccos(np.clip(np.sum(maps.normal * gt.normal, -1), -1, 1)))[m]
    # no decoder in the way: the fit is close to exact (top-board LEDs only, so judge the median)
    assert np.median(ang) < 2.0
    assert np.median(np.abs(maps.rho_d - gt.rho_d)[m]) < 0.03
    hi, lo = np.maximum(maps.alpha_x, maps.alpha_y)[m], np.minimum(maps.alpha_x, maps.alpha_y)[m]
    assert abs(np.median(hi) / 0.25 - 1) < 0.2 and abs(np.median(lo) / 0.12 - 1) < 0.2


def test_cancel_then_resume_skips_finished_chunks(patterns_session, plain_maps, tmp_path, monkeypatch):
    import pipeline.fit
    from pipeline.maps.svbrdf import load_maps
    from pipeline.reconstruct import reconstruct_steps

    out = tmp_path / "maps"
    fitted = []
    real_fit = pipeline.fit.fit_lumitexels

    def counting_fit(rig, lum, pos, **kw):
        fitted.append(int(lum.shape[0]))
        return real_fit(rig, lum, pos, **kw)

    monkeypatch.setattr(pipeline.fit, "fit_lumitexels", counting_fit)
    stop = {"now": False}
    with pytest.raises(CancelledError):
        for ev in reconstruct_steps(patterns_session, out, chunk_pixels=12, cancel=lambda: stop["now"]):
            if ev.stage == "fit":
                stop["now"] = True  # cancel after the first chunk
    chunks = sorted((out / ".partial").glob("chunk_*.npz"))
    assert len(chunks) == 1 and not (out / "maps.json").exists()
    first = list(fitted)
    fitted.clear()
    events = list(reconstruct_steps(patterns_session, out, chunk_pixels=12))
    assert events[0].message.startswith("resuming: 12 of")
    total = events[-1].total
    assert sum(fitted) == total - 12 and sum(first) == 12  # nothing fitted twice
    resumed = load_maps(out)
    fresh = load_maps(plain_maps[0])  # the same chunking, run in one go
    np.testing.assert_allclose(resumed.normal, fresh.normal, atol=1e-5)
    np.testing.assert_allclose(resumed.rho_d, fresh.rho_d, atol=1e-5)


def test_stale_partial_discarded_and_measurements_memory_mapped(patterns_session, tmp_path, monkeypatch):
    """Partial results of other inputs are thrown away; large measurements go to a memmap."""
    import pipeline.reconstruct as rec
    from pipeline.maps.svbrdf import load_maps

    out = tmp_path / "maps"
    (out / rec.PARTIAL).mkdir(parents=True)
    stale = '{"format": "lumistage-reconstruct-state", "fingerprint": "x"}'
    (out / rec.PARTIAL / "state.json").write_text(stale)
    np.savez(out / rec.PARTIAL / "chunk_00000.npz", junk=np.zeros(3))
    monkeypatch.setattr(rec, "RAM_BUDGET_BYTES", 1024)
    events, mapped = [], []
    for ev in rec.reconstruct_steps(patterns_session, out, chunk_pixels=1000):
        events.append(ev)
        if ev.stage == "fit":
            mapped.append((out / rec.PARTIAL / "measurements.npy").exists())
    assert not any(e.message.startswith("resuming") for e in events)
    assert mapped and all(mapped)
    assert load_maps(out).mask.any() and not (out / rec.PARTIAL).exists()


def test_bad_inputs_give_one_line_errors(patterns_session, tmp_path, capsys):
    from app.cli.main import main
    from pipeline.reconstruct import reconstruct_session

    with pytest.raises(LumistageError, match="not a Lumistage session"):
        reconstruct_session(tmp_path / "nothing", tmp_path / "maps")
    with pytest.raises(LumistageError, match="must not be the session folder"):
        reconstruct_session(patterns_session, patterns_session)
    broken = tmp_path / "broken"
    import shutil

    shutil.copytree(patterns_session, broken)
    doc = json.loads((broken / "manifest.json").read_text())
    doc["images"] = doc["images"][:5]
    (broken / "manifest.json").write_text(json.dumps(doc))
    assert main(["reconstruct", str(broken), "--out", str(tmp_path / "m")]) == 1
    assert "incomplete" in capsys.readouterr().err


def test_calibration_scales_the_albedo(patterns_session, plain_maps, tmp_path, mini_rig):
    import shutil

    from pipeline.calibration.model import Calibration
    from pipeline.maps.svbrdf import load_maps
    from pipeline.reconstruct import reconstruct_session

    plain = load_maps(plain_maps[0])
    calibrated = tmp_path / "session"
    shutil.copytree(patterns_session, calibrated)
    cal = Calibration.new(mini_rig)
    cal.albedo_scale = 0.5
    cal.save(tmp_path / "calibration.json")
    doc = json.loads((calibrated / "manifest.json").read_text())
    doc["calibration"] = {"path": str(tmp_path / "calibration.json"), "sha256": ""}
    (calibrated / "manifest.json").write_text(json.dumps(doc))
    maps = load_maps(reconstruct_session(calibrated, tmp_path / "cal", chunk_pixels=1000))
    m = maps.mask & plain.mask & (plain.rho_d.mean(-1) > 0.05)
    ratio = np.median(maps.rho_d[m] / np.maximum(plain.rho_d[m], 1e-6))
    assert 0.35 < ratio < 0.65  # the decoder is nonlinear, so only about half
    assert maps.metadata["calibration"].endswith("calibration.json")


def test_bench_decode_figures_are_consistent():
    from pipeline.bench.reconstruct import measure_decode

    r = measure_decode("mini-16", 256, 1, "cpu")
    assert r["batch"] == 256 and r["decode_lumitexels_per_s"] > 0 and r["bare_decoder_lumitexels_per_s"] > 0
    assert r["glue_fraction"] == pytest.approx(
        1 - r["decode_lumitexels_per_s"] / r["bare_decoder_lumitexels_per_s"], abs=1e-9)


def test_bench_stages_split_one_chunk():
    from pipeline.bench.reconstruct import measure_stages

    r = measure_stages("mini-16", "brushed-metal", 12, 4, 48, 1, "cpu")
    assert set(r["stage_seconds"]) == {"decode", "geometry", "fit", "refine", "confidence"}
    assert all(v >= 0 for v in r["stage_seconds"].values()) and 0 < r["pixels"] <= 48
    assert r["seconds"] == pytest.approx(sum(r["stage_seconds"].values()))


def test_a_session_moved_with_its_model_still_reconstructs(patterns_session, tmp_path):
    import shutil

    from pipeline.acquisition.session import Session
    from pipeline.reconstruct import _Plan

    moved = tmp_path / "moved"
    shutil.copytree(patterns_session.parent, moved)
    manifest = moved / "session" / "manifest.json"
    doc = json.loads(manifest.read_text())
    assert doc["model"]["path_from_session"] == "../model"
    doc["model"]["path"] = str(tmp_path / "gone" / "model")  # the original place no longer exists
    manifest.write_text(json.dumps(doc))
    s = Session.open(moved / "session")
    assert s.locate("model") == moved / "session" / ".." / "model"
    plan = _Plan(s, None, "cpu")  # loads the model, checks its hash and patterns
    assert plan.model is not None and plan.model.sha256 == doc["model"]["sha256"]
    doc["model"]["path_from_session"] = "../nowhere"
    manifest.write_text(json.dumps(doc))
    with pytest.raises(LumistageError, match="model is not at"):
        Session.open(moved / "session").locate("model")


def test_the_confidence_summary_names_the_undetermined_roughness() -> None:
    from pipeline.maps.confidence import ConfidenceMaps, summary_text

    shape = (4, 5)
    normal = np.full(shape, 0.3, np.float32)
    lx = np.full(shape, 0.1, np.float32)
    ly = lx.copy()
    ly[0] = 1.0  # a row of texels whose roughness is known only to a factor e
    mask = np.ones(shape, bool)
    mask[3] = False  # outside the sample: the caps, not counted
    normal[3], lx[3], ly[3] = 90.0, 5.0, 5.0
    text = summary_text(ConfidenceMaps(normal, normal, lx, ly), mask)
    assert text.startswith("confidence (medians): normal ±0.3°, roughness within a factor 1.1")
    assert "undetermined (beyond a factor 1.65) on 33 % of the texels" in text
    assert "undetermined" not in summary_text(ConfidenceMaps(normal, normal, lx, lx), mask)
    assert summary_text(ConfidenceMaps(normal, normal, lx, ly), np.zeros(shape, bool)) == \
        "confidence: no texel to summarise"
