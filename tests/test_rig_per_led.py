"""Version-2 rig files (issue 16): boards as any list of LEDs with per-LED position, normal,
power (grey or RGB) and angular profile; every consumer uses the per-LED values."""

from __future__ import annotations

import copy
import json
from pathlib import Path

import numpy as np
import pytest
import torch

from pipeline.errors import FileFormatError
from pipeline.physics.lumitexel import RigTensors, render_lumitexels
from pipeline.physics.rig import led_list_document, load_rig, rig_from_dict
from pipeline.resources import resource_path

# hashes of the shipped version-1 rigs: models and sessions record them, so they must not move
SHIPPED_HASH_PREFIX = {"mini": "b6db87a6172f"}


def _perturbed_doc(seed: int = 0) -> tuple[dict, np.ndarray, np.ndarray, np.ndarray]:
    rig = load_rig("mini")
    rng = np.random.default_rng(seed)
    pos = rig.positions + rng.normal(0, 1.5, rig.positions.shape)
    nrm = rig.normals + rng.normal(0, 0.035, rig.normals.shape)
    nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
    exps = rng.uniform(0.5, 2.0, rig.num_leds)
    rgb = rig.power_rgb * rng.uniform(0.9, 1.1, (rig.num_leds, 3))
    profiles = [{"type": "cosine_power", "exponent": float(e)} for e in exps]
    return led_list_document(rig, pos, nrm, rgb, profiles), pos, nrm, exps


def test_version_1_files_load_with_their_old_hash() -> None:
    for name, prefix in SHIPPED_HASH_PREFIX.items():
        assert load_rig(name).hash.startswith(prefix)
    raw = json.loads(resource_path("rigs", "mini.json").read_text())
    assert raw["version"] == 1


def test_per_led_values_round_trip_through_a_file(tmp_path: Path) -> None:
    doc, pos, nrm, exps = _perturbed_doc()
    path = tmp_path / "cal-rig.json"
    path.write_text(json.dumps(doc))
    rig = load_rig(path)
    nominal = load_rig("mini")
    assert rig.num_leds == nominal.num_leds
    assert [b.name for b in rig.boards] == [b.name for b in nominal.boards]
    assert np.allclose(rig.positions, pos) and np.allclose(rig.normals, nrm)
    assert np.allclose(rig.layout, nominal.layout)
    assert rig.has_rgb_power and np.allclose(rig.power, rig.power_rgb.mean(axis=1))
    c = np.full(rig.num_leds, 0.6)
    assert np.allclose(rig.profile_values(c), 0.6**exps)
    assert rig.hash != nominal.hash
    assert rig.led_location(100) == ("right", 0, 4)


def test_renderer_uses_each_leds_normal_profile_and_position() -> None:
    doc, pos, nrm, exps = _perturbed_doc()
    rig = rig_from_dict(doc)
    t = RigTensors.from_rig(rig, dtype=torch.float64)
    p = torch.tensor([[5.0, -3.0, 0.0]], dtype=torch.float64)
    n = torch.tensor([[0.0, 0.0, 1.0]], dtype=torch.float64)
    tan = torch.tensor([[1.0, 0.0, 0.0]], dtype=torch.float64)
    one = torch.ones(1, dtype=torch.float64)
    m = render_lumitexels(t, p, n, tan, 0.5 * one, 0 * one, 0.3 * one, 0.3 * one)[0].numpy()
    # Lambertian reference built per LED from the file's own values
    d = pos - p.numpy()[0]
    r = np.linalg.norm(d, axis=1)
    wi = d / r[:, None]
    cos_l = np.clip(-(wi * nrm).sum(1), 0, None)
    ref = rig.power * cos_l**exps * cos_l * np.clip(wi[:, 2], 0, None) / r**2 * 0.5 / np.pi
    assert np.allclose(m, ref, rtol=2e-3, atol=1e-9)  # Ψ is tabulated at 257 cosines


def test_virtual_camera_uses_rgb_power() -> None:
    from pipeline.acquisition.samples import builtin_sample
    from pipeline.acquisition.virtual_camera import VirtualCamera

    rig = load_rig("mini")
    doc = led_list_document(rig, rig.positions, rig.normals, rig.power_rgb * np.array([1.0, 0.5, 0.25]),
                            [{"type": "uniform"}] * rig.num_leds)
    rgb_rig = rig_from_dict(doc)
    sample = builtin_sample("diffuse-patch", 32)
    state = np.zeros(rig.num_leds)
    state[620] = 1.0
    grey = VirtualCamera(rig, sample, lambda: state, binning=4).radiance()
    tinted = VirtualCamera(rgb_rig, sample, lambda: state, binning=4).radiance()
    lit = grey[..., 0] > 0
    assert lit.sum() > 10
    # E_l,ch = E_l,grey-file · (1, .5, .25); the grey E is their mean (7/12 of the old one)
    ratio = tinted[lit] / grey[lit]
    assert np.allclose(ratio, [1.0, 0.5, 0.25], rtol=1e-4)


@pytest.mark.parametrize(
    ("mutate", "field", "problem"),
    [
        (lambda d: d["boards"][0]["leds"][3].update(normal=[0, 0, 2]), "boards[0].leds[3].normal", "unit"),
        (lambda d: d["boards"][1]["leds"][0].update(power=[1, -1, 1]), "boards[1].leds[0].power", ">= 0"),
        (lambda d: d["boards"][1]["leds"][0].update(power=[1, 1]), "boards[1].leds[0].power", "3 numbers"),
        (lambda d: d["boards"][2]["leds"][5].pop("position"), "boards[2].leds[5].position", "missing"),
        (lambda d: d["boards"][2]["leds"][5].update(layout=[0, "a"]), "boards[2].leds[5].layout[1]",
         "number"),
        (lambda d: d["boards"][4]["leds"][0].update(profile={"type": "cosine_power", "exponent": -1}),
         "boards[4].leds[0].profile.exponent", ">= 0"),
        (lambda d: d["boards"][3].update(leds=[]), "boards[3].leds", "non-empty"),
        (lambda d: d.update(version=1), "boards[0].leds", "version 2"),
        (lambda d: d["boards"][0]["leds"][0].update(position=[0, 0, -1]), "boards[0]", "below"),
    ],
)
def test_bad_per_led_fields_are_named(tmp_path: Path, mutate, field: str, problem: str) -> None:
    doc = copy.deepcopy(_perturbed_doc()[0])
    mutate(doc)
    path = tmp_path / "bad.json"
    path.write_text(json.dumps(doc))
    with pytest.raises(FileFormatError) as info:
        load_rig(path)
    assert field in str(info.value) and problem in str(info.value) and str(path) in str(info.value)


def test_layout_pictures_and_export_of_a_per_led_rig(tmp_path: Path) -> None:
    from pipeline.physics.layout_image import box_view_image, label_boards, pattern_image

    doc, pos, _nrm, _exps = _perturbed_doc()
    path = tmp_path / "cal-rig.json"
    path.write_text(json.dumps(doc))
    rig = load_rig(path)
    img = label_boards(rig, pattern_image(rig, np.linspace(0, 1, rig.num_leds)))
    nominal = load_rig("mini")
    assert img.shape == pattern_image(nominal, np.zeros(nominal.num_leds)).shape  # same net, same cells
    assert box_view_image(rig).ndim == 3
    from app.cli.main import main

    out = tmp_path / "leds.npz"
    assert main(["rig", "export", str(path), "--out", str(out)]) == 0
    data = np.load(out)
    assert np.allclose(data["position"], pos) and np.allclose(data["power_rgb"], rig.power_rgb)
    assert rig.summary()["per_led"] and rig.summary()["version"] == 2
    assert not nominal.summary()["per_led"] and nominal.summary()["version"] == 1


def test_led_power_calibration_applies_to_a_per_led_rig() -> None:
    from pipeline.calibration.model import Calibration

    doc, _pos, _nrm, _exps = _perturbed_doc()
    doc["boards"][0]["leds"][0]["power"] = 1000.0  # one grey LED among RGB ones
    rig = rig_from_dict(doc)
    cal = Calibration.new(rig)
    cal.led_power = np.linspace(0.5, 1.5, rig.num_leds)
    out = cal.apply_to_rig(rig)
    assert np.allclose(out.power_rgb, rig.power_rgb * cal.led_power[:, None])
    assert out.power_rgb[0].tolist() == [500.0] * 3


def test_a_model_of_the_nominal_rig_refuses_a_calibrated_rig() -> None:
    from pipeline.errors import LumistageError
    from pipeline.ldae.modelio import load_model

    rig = rig_from_dict(_perturbed_doc()[0])
    load_model("mini-16", load_rig("mini"))
    with pytest.raises(LumistageError, match=r"trained for the nominal rig 'mini'.*a calibrated rig needs "
                       r"a model trained for it: lumistage train --rig"):
        load_model("mini-16", rig)
    with pytest.raises(LumistageError, match="train or pick a model for this rig"):
        load_model("mini-16", load_rig("kang2018-gt"))  # another rig altogether: the plain message
