"""Validation photographs: chosen, recorded, captured (also added later), and scored by lumistage validate."""

from __future__ import annotations

import json
import shutil
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from pipeline.errors import LumistageError

BINNING = 8  # 32 x 25 pixel camera


def _capture(folder: Path, rig, sample, validation=None, seed=3):
    from pipeline.acquisition.capture import run_capture
    from pipeline.acquisition.geometry import PinholeCamera
    from pipeline.acquisition.session import MANIFEST, Session
    from pipeline.acquisition.setup import CameraSpec, open_capture_rig

    crig = open_capture_rig(rig, "virtual", CameraSpec("virtual"), binning=BINNING, seed=seed,
                            sample_maps=sample)
    try:
        cam = crig.camera
        if (folder / MANIFEST).exists():
            session = Session.open(folder)
        else:
            patterns = np.random.default_rng(0).integers(0, 256, (4, rig.num_leds)).astype(np.uint8)
            view = PinholeCamera.from_rig(rig.camera).resized(cam.width, cam.height)
            session = Session.create(folder, rig=rig, kind="patterns", camera=cam.describe(),
                                     camera_model=view, patterns=patterns,
                                     model={"name": "test", "sha256": "0" * 64},
                                     ground_truth=sample)
        events = list(run_capture(session, cam, crig.controller, validation=validation))
    finally:
        crig.close()
    return Session.open(folder), events


@pytest.fixture(scope="module")
def sample():
    from pipeline.acquisition.samples import builtin_sample

    return builtin_sample("brushed-metal", 16)


@pytest.fixture(scope="module")
def validated_session(tmp_path_factory, mini_rig, sample):
    """A session captured without validation photographs, then given 4 by a resumed capture."""
    from pipeline.acquisition.validation_lights import choose_validation_lights

    folder = tmp_path_factory.mktemp("val") / "session"
    _capture(folder, mini_rig, sample)
    before = json.loads((folder / "manifest.json").read_text())["images"]
    _, events = _capture(folder, mini_rig, sample, choose_validation_lights(mini_rig, 4, seed=1), seed=11)
    return folder, before, events


def test_validation_lights_are_seeded_spread_and_recorded(mini_rig):
    from pipeline.acquisition.validation_lights import choose_validation_lights

    a = choose_validation_lights(mini_rig, 8, seed=4)
    assert np.array_equal(a.patterns, choose_validation_lights(mini_rig, 8, seed=4).patterns)
    assert not np.array_equal(a.patterns, choose_validation_lights(mini_rig, 8, seed=5).patterns)
    assert a.kinds == ["led"] * 6 + ["pattern"] * 2
    boards = mini_rig.board_index[[led for led in a.leds if led >= 0]]
    assert len(set(boards[:5].tolist())) == 5  # one LED of each of the five boards before a second
    for k, led in enumerate(a.leds[:6]):
        assert a.patterns[k, led] == 255 and np.count_nonzero(a.patterns[k]) == 1
    assert np.count_nonzero(a.patterns[6]) > mini_rig.num_leds // 2  # a random pattern lights most LEDs
    with pytest.raises(LumistageError, match="validation"):
        choose_validation_lights(mini_rig, 0)


def test_validation_added_to_a_finished_session_retakes_nothing(validated_session):
    from pipeline.acquisition.session import Session

    folder, before, events = validated_session
    s = Session.open(folder)
    assert s.complete and s.validation_count == 4 and not s.validation_missing()
    assert json.loads((folder / "manifest.json").read_text())["images"] == before  # same hashes and times
    assert [e.stage for e in events if e.stage in ("image", "validation")] == ["validation"] * 4
    img = s.validation_image(0)
    assert img.shape == (25, 32, 3) and img.max() > 0
    lights = s.validation_lights()
    assert lights.seed == 1 and lights.kinds.count("pattern") == 1
    # a different count is refused, the same one is a no-op
    from pipeline.acquisition.validation_lights import choose_validation_lights

    with pytest.raises(LumistageError, match="already records 4 validation lights"):
        s.add_validation(choose_validation_lights(s.rig(), 6))
    s.add_validation(choose_validation_lights(s.rig(), 4, seed=9))
    assert Session.open(folder).validation_lights().seed == 1


def test_a_changed_validation_photograph_is_refused_and_retaken(validated_session, tmp_path, mini_rig,
                                                                 sample):
    from pipeline.acquisition.session import Session

    folder = Path(shutil.copytree(validated_session[0], tmp_path / "s"))
    (folder / "validation" / "0002.exr").write_bytes((folder / "validation" / "0001.exr").read_bytes())
    with pytest.raises(LumistageError, match=r"SHA-256 manifest\.json recorded for validation photograph 2"):
        Session.open(folder).validation_image(2)
    s, events = _capture(folder, mini_rig, sample, seed=21)
    assert any("validation photograph 2" in e.message for e in events if e.stage == "verify")
    assert [e.index for e in events if e.stage == "validation"] == [2]
    s.validation_image(2)


def test_sessions_without_validation_still_open_and_say_how_to_add_it(tmp_path, validated_session):
    from pipeline.acquisition.session import Session
    from pipeline.validation.report import validate_session

    folder = Path(shutil.copytree(validated_session[0], tmp_path / "old"))
    doc = json.loads((folder / "manifest.json").read_text())
    del doc["validation"]  # as written before validation photographs existed
    (folder / "manifest.json").write_text(json.dumps(doc))
    s = Session.open(folder)
    assert s.validation_count == 0 and s.validation_missing() == []
    with pytest.raises(LumistageError, match=r"capture --resume --out .* --validation 8"):
        validate_session(folder, folder / "ground_truth", tmp_path / "v")


def test_validate_scores_true_maps_high_and_spoilt_maps_low(validated_session, tmp_path):
    from pipeline.maps.svbrdf import load_maps, save_maps
    from pipeline.validation.report import read_validation, validate_session

    folder = validated_session[0]
    truth = load_maps(folder / "ground_truth")
    good = validate_session(folder, folder / "ground_truth", tmp_path / "good")
    # the true maps through the session's camera model reproduce the photographs up to noise
    assert good["overall"]["psnr_db_mean"] > 35 and good["overall"]["ssim_mean"] > 0.95
    for p in good["photographs"]:
        assert abs(p["residual"]["rendered_over_photographed"] - 1) < 0.03 and p["pixels"] > 300
    spoilt = save_maps(replace(truth, alpha_x=np.minimum(truth.alpha_x * 2.5, 1), rho_d=truth.rho_d * 0.6),
                       tmp_path / "spoilt")
    bad = validate_session(folder, spoilt, tmp_path / "bad")
    assert bad["overall"]["psnr_db_mean"] < good["overall"]["psnr_db_mean"] - 8
    assert len(bad["worst_regions"]) == 5
    rep = read_validation(tmp_path / "bad")
    assert rep["format"] == "lumistage-validation" and len(rep["photographs"]) == 4
    import cv2

    png = cv2.imread(str(tmp_path / "bad" / "validation.png"))
    assert png is not None and png.shape[0] > 4 * 25 and png.shape[1] > 3 * 32


def test_validate_command_prints_scores_and_writes_into_the_maps_folder(validated_session, tmp_path, capsys):
    from app.cli.main import main

    folder = validated_session[0]
    maps = Path(shutil.copytree(folder / "ground_truth", tmp_path / "maps"))
    assert main(["validate", str(folder), str(maps)]) == 0
    out = capsys.readouterr().out
    assert "overall over 4 photographs: PSNR" in out and (maps / "validation.json").exists()
    assert main(["validate", str(folder), str(tmp_path / "nowhere")]) == 1


def test_colour_maps_are_symmetric_and_bounded():
    from pipeline.maps.colormaps import diverging
    from pipeline.validation.figure import nice_ceiling

    c = diverging(np.array([-2.0, -1.0, 0.0, 1.0, 2.0]), 1.0)
    assert (c[0] == c[1]).all() and (c[3] == c[4]).all()  # clipped beyond the limit
    assert c[1, 2] > c[1, 0] and c[3, 0] > c[3, 2] and c[2].min() > 240  # blue, red, near-white
    assert [nice_ceiling(v) for v in (0.03, 0.21, 0.24, 0.9, 3.1)] == [0.05, 0.25, 0.25, 1.0, 5.0]


def test_batch_validate_ranks_a_library_and_names_the_session_without_maps(validated_session, tmp_path,
                                                                          capsys):
    """batch validate over the maps batch reconstruct would have written (OUT_ROOT/<session name>):
    true maps score high, spoilt ones lower and rank first, a session without maps is named and
    the others still go on; the command prints the table and exits 1."""
    from app.cli.main import main
    from pipeline.batch_validate import REPORT_NAME, batch_validate_steps
    from pipeline.maps.svbrdf import load_maps, save_maps

    folder = validated_session[0]
    sessions = {name: Path(shutil.copytree(folder, tmp_path / "sessions" / name))
                for name in ("true", "spoilt", "unreconstructed")}
    root = tmp_path / "library"
    truth = load_maps(folder / "ground_truth")
    save_maps(truth, root / "true")
    save_maps(replace(truth, rho_d=truth.rho_d * 0.6), root / "spoilt")
    order = [sessions["unreconstructed"], sessions["true"], sessions["spoilt"]]
    results = list(batch_validate_steps(order, root))
    outcomes = {Path(o.session).name: o for o in results[-1][2]}
    assert len(results) == 3
    missing = outcomes["unreconstructed"]
    assert missing.status == "failed" and "no maps.json" in missing.error
    assert outcomes["true"].status == "done" and outcomes["true"].psnr_db_mean > 35
    assert outcomes["spoilt"].status == "done"
    assert outcomes["spoilt"].psnr_db_mean < outcomes["true"].psnr_db_mean - 5
    assert (root / "true" / "validation.json").exists() and (root / "spoilt" / "validation.png").exists()
    report = json.loads((root / REPORT_NAME).read_text())
    assert report["format"] == "lumistage-batch-validate-report"
    assert report["counts"] == {"done": 2, "failed": 1, "not run": 0}
    assert report["ranking"] == [str(sessions["spoilt"]), str(sessions["true"])]  # worst first
    capsys.readouterr()
    code = main(["batch", "validate", *map(str, order), "--out-root", str(root)])
    captured = capsys.readouterr()
    assert code == 1 and "1 of 3 sessions failed validation" in captured.err
    assert "PSNR mean" in captured.out and "spoilt" in captured.out and "no maps.json" in captured.out
