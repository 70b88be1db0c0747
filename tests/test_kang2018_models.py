"""The shipped models of the paper's 10,240-LED rig: they load, fit in the repository, their
8-bit patterns upload and verify on the (virtual) controller, and a small session reconstructs."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.resources import resource_path

KANG2018_MODELS = ("kang2018-32", "kang2018-32-pca")
MAX_WEIGHTS_BYTES = 32 * 1024 * 1024


def _shipped(name: str) -> None:
    if not (resource_path("models", name) / "model.json").exists():
        pytest.fail(f"{name} is not in resources/models/")


@pytest.mark.parametrize("name", KANG2018_MODELS)
def test_shipped_kang2018_model_loads_for_its_rig_and_is_small(name, full_rig):
    from pipeline.ldae.modelio import WEIGHTS, load_model

    _shipped(name)
    model = load_model(name, full_rig)
    assert model.num_patterns == 32 and model.num_leds == 10_240
    assert model.kind == ("pca" if name.endswith("-pca") else "ldae")
    assert (model.path / WEIGHTS).stat().st_size <= MAX_WEIGHTS_BYTES
    p = model.patterns_uint8()
    assert p.shape == (32, 10_240) and p.dtype == np.uint8 and p.max() > 0


@pytest.mark.parametrize("name", KANG2018_MODELS)
def test_shipped_kang2018_patterns_upload_and_verify(name, full_rig):
    from pipeline.device import LedControllerClient, start_virtual_controller
    from pipeline.ldae.modelio import load_model

    _shipped(name)
    patterns = load_model(name, full_rig).patterns_uint8()
    handle = start_virtual_controller(full_rig, slots=32)
    with handle, LedControllerClient.open(handle.url) as client:
        client.upload_and_verify(patterns)
        client.show(31)
        np.testing.assert_array_equal(handle.controller.led_state(), patterns[31] / 255.0)


def test_small_kang2018_session_reconstructs(tmp_path, full_rig):
    """A few hundred texels of a virtual kang2018 capture under the shipped patterns, reconstructed."""
    from pipeline.acquisition.samples import load_sample
    from pipeline.demo import capture_virtual
    from pipeline.maps.svbrdf import load_maps
    from pipeline.reconstruct import reconstruct_session

    _shipped("kang2018-32")
    truth = load_sample("brushed-metal", 16)  # 256 texels of 7.5 mm
    for _ in capture_virtual(tmp_path / "session", full_rig, truth, olat=False, model="kang2018-32",
                             binning=40, seed=0, cancel=None, stage="capture"):
        pass
    maps = load_maps(reconstruct_session(tmp_path / "session", tmp_path / "maps", decode="luminance"))
    m = maps.mask
    assert maps.shape == (16, 16) and m.mean() > 0.8
    assert maps.metadata["rig"]["name"] == "kang2018" and maps.metadata["decode"] == "luminance"
    ang = np.degrees(np.arccos(np.clip(np.sum(maps.normal * truth.normal, -1), -1, 1)))[m]
    assert np.median(ang) < 10.0
    assert np.all(np.isfinite(maps.rho_d)) and np.median(np.abs(maps.rho_d - truth.rho_d)[m]) < 0.15
