"""The rig model: built-in rigs, validation of rig files, and the rig commands."""

from __future__ import annotations

import copy
import json
from pathlib import Path

import numpy as np
import pytest

from app.cli.main import main
from pipeline.errors import FileFormatError, LumistageError
from pipeline.physics.rig import load_rig, rig_from_dict
from pipeline.physics.rig_presets import PRESETS, brightest_led_gain
from pipeline.resources import resource_path


@pytest.mark.parametrize(
    ("name", "count", "boards"),
    [
        ("kang2018", 10240, {"top": (64, 48), "front": (64, 32), "back": (64, 32),
                             "left": (48, 32), "right": (48, 32)}),
        ("kang2018-gt", 2560, {"top": (32, 24), "front": (32, 16), "back": (32, 16),
                               "left": (24, 16), "right": (24, 16)}),
        ("mini", 640, {"top": (16, 12), "front": (16, 8), "back": (16, 8),
                       "left": (12, 8), "right": (12, 8)}),
    ],
)
def test_builtin_rig_counts(name: str, count: int, boards: dict) -> None:
    rig = load_rig(name)
    assert rig.num_leds == count
    assert {b.name: (b.columns, b.rows) for b in rig.boards} == boards
    assert rig.positions.shape == (count, 3)
    assert rig.layout.shape == (count, 2)


def test_leds_inside_box_and_facing_the_sample(full_rig) -> None:
    half = np.array(full_rig.box_size) * np.array([0.5, 0.5, 1.0])
    pos = full_rig.positions
    assert np.all(np.abs(pos[:, :2]) <= half[:2] + 1e-9)
    assert np.all((pos[:, 2] > 0) & (pos[:, 2] <= half[2] + 1e-9))
    # every LED's normal points towards the sample centre's half-space
    to_centre = -pos / np.linalg.norm(pos, axis=1, keepdims=True)
    assert np.all(np.sum(full_rig.normals * to_centre, axis=1) > 0)


def test_ground_truth_rig_is_a_subset_of_the_full_rig(full_rig, gt_rig) -> None:
    full = {tuple(np.round(p, 6)) for p in full_rig.positions}
    assert all(tuple(np.round(p, 6)) in full for p in gt_rig.positions)
    assert np.allclose(gt_rig.power, full_rig.power[0])


def test_camera_at_45_degrees_looking_at_the_centre(mini_rig) -> None:
    cam = mini_rig.camera
    assert cam.elevation_deg() == pytest.approx(45.0)
    assert np.allclose(cam.look_at, 0)
    rot = cam.rotation()
    assert np.allclose(rot @ rot.T, np.eye(3))
    forward = (cam.look_at - cam.position) / np.linalg.norm(cam.look_at - cam.position)
    assert np.allclose(rot[2], forward)


@pytest.mark.parametrize("name", ["kang2018", "mini"])
def test_power_normalises_white_lambertian_peak_to_one(name: str) -> None:
    rig = load_rig(name)
    gain = brightest_led_gain(rig.positions, rig.normals)
    assert rig.power[0] / np.pi * gain == pytest.approx(1.0, rel=1e-5)


def test_shipped_rig_files_match_the_generator(tmp_path: Path) -> None:
    for name, make in PRESETS.items():
        shipped = json.loads(resource_path("rigs", f"{name}.json").read_text())
        assert shipped == json.loads(json.dumps(make())), name


def test_led_location_and_hash(mini_rig) -> None:
    assert mini_rig.led_location(0) == ("left", 0, 0)
    assert mini_rig.led_location(96) == ("right", 0, 0)
    assert mini_rig.led_location(639)[0] == "top"
    with pytest.raises(LumistageError, match="out of range"):
        mini_rig.led_location(640)
    assert len(mini_rig.hash) == 64
    assert mini_rig.hash != load_rig("kang2018").hash


def _mini_doc() -> dict:
    return json.loads(resource_path("rigs", "mini.json").read_text())


@pytest.mark.parametrize(
    ("mutate", "field", "problem"),
    [
        (lambda d: d.pop("camera"), "camera", "missing"),
        (lambda d: d.update(version=7), "version", "not supported"),
        (lambda d: d["boards"][2].update(columns=0), "boards[2].columns", "positive integer"),
        (lambda d: d["boards"][1].update(normal=[0, 0, 2]), "boards[1].normal", "unit vector"),
        (lambda d: d["boards"][0].update(power=[1.0, 2.0]), "boards[0].power", "for 96 LEDs"),
        (lambda d: d["boards"][0].update(name="top"), "boards[4].name", "duplicate"),
        (lambda d: d["camera"]["intrinsics"].update(fx="x"), "camera.intrinsics.fx", "number"),
        (lambda d: d["camera"].update(position=[0, 0, -5]), "camera.position", "above"),
        (lambda d: d["boards"][0].update(profile={"type": "laser"}), "boards[0].profile.type",
         "unknown"),
        (lambda d: d["sample_region"].update(size=[0, 1]), "sample_region.size", "positive"),
    ],
)
def test_bad_rig_names_file_and_field(tmp_path: Path, mutate, field: str, problem: str) -> None:
    doc = _mini_doc()
    mutate(doc)
    path = tmp_path / "bad-rig.json"
    path.write_text(json.dumps(doc))
    with pytest.raises(FileFormatError) as info:
        load_rig(path)
    message = str(info.value)
    assert str(path) in message and field in message and problem in message


def test_rig_file_syntax_error_and_unknown_name(tmp_path: Path) -> None:
    path = tmp_path / "broken.json"
    path.write_text('{"format": "lumistage-rig",\n "version": 1,,}')
    with pytest.raises(FileFormatError, match=r"broken.json: line 2"):
        load_rig(path)
    with pytest.raises(LumistageError, match="no rig named 'nosuchrig'"):
        load_rig("nosuchrig")


def test_profiles_are_read_and_evaluated() -> None:
    doc = _mini_doc()
    doc["boards"][0]["profile"] = {"type": "cosine_power", "exponent": 2.0}
    doc["boards"][1]["profile"] = {"type": "table", "cos_theta": [0, 1], "value": [0.5, 1.0]}
    rig = rig_from_dict(doc)
    vals = rig.profile_values(np.full(rig.num_leds, 0.5))
    assert np.allclose(vals[:96], 0.25) and np.allclose(vals[96:192], 0.75)
    assert np.allclose(vals[192:], 1.0)
    assert not rig.has_uniform_profile
    bad = copy.deepcopy(doc)
    bad["boards"][1]["profile"]["cos_theta"] = [1, 0]
    with pytest.raises(FileFormatError, match="strictly increasing"):
        rig_from_dict(bad, "x.json")


def test_rig_info_json(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["rig", "info", "kang2018", "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["name"] == "kang2018" and info["num_leds"] == 10240
    assert {b["name"]: b["columns"] * b["rows"] for b in info["boards"]}["top"] == 3072
    assert info["camera"]["elevation_deg"] == pytest.approx(45.0)


def test_rig_export_and_show(tmp_path: Path, mini_rig) -> None:
    out = tmp_path / "leds.npz"
    assert main(["rig", "export", "mini", "--out", str(out)]) == 0
    data = np.load(out)
    assert data["position"].shape == (640, 3) and data["normal"].shape == (640, 3)
    assert data["power"].shape == (640,) and data["layout"].shape == (640, 2)
    assert np.allclose(data["position"], mini_rig.positions)
    png = tmp_path / "rig.png"
    assert main(["rig", "show", "mini", "--out", str(png)]) == 0
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_cli_errors_are_one_line(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    bad = tmp_path / "bad.json"
    bad.write_text("{}")
    assert main(["rig", "info", str(bad)]) == 1
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and err.startswith("lumistage: error:") and "format" in err
