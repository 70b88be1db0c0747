"""The demo's scoring pieces, and one tiny end-to-end run of the whole chain."""

from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pytest

from pipeline.errors import LumistageError


def _maps(seed: int = 0, h: int = 12, w: int = 12):
    from test_render import random_maps

    return random_maps(h, w, seed)


def test_parameter_errors_zero_for_identical_and_measure_perturbations():
    from pipeline.demo import parameter_errors

    gt = _maps()
    mask = np.ones(gt.shape, bool)
    same = parameter_errors(gt, gt, mask)
    assert same["normal_angle_deg_mean"] < 0.05 and same["rho_d_abs_error_mean"] == 0
    assert same["roughness_log_error_mean"] == 0
    # swapping αx and αy (and rotating the tangent) is the same BRDF: no roughness error
    swapped = replace(gt, alpha_x=gt.alpha_y, alpha_y=gt.alpha_x)
    assert parameter_errors(gt, swapped, mask)["roughness_log_error_mean"] == 0
    worse = replace(gt, rho_d=np.clip(gt.rho_d + 0.1, 0, 2), alpha_x=gt.alpha_x * np.e,
                    alpha_y=gt.alpha_y * np.e)
    err = parameter_errors(gt, worse, mask)
    assert err["rho_d_abs_error_mean"] == pytest.approx(0.1, abs=1e-6)
    assert err["roughness_log_error_mean"] == pytest.approx(1.0, abs=1e-5)
    tilted = replace(gt, normal=np.broadcast_to(np.array([0, np.sin(0.2), np.cos(0.2)], np.float32),
                                                gt.normal.shape).copy())
    assert parameter_errors(gt, tilted, mask)["normal_angle_deg_mean"] > 1


def test_roughness_error_is_also_given_over_the_texels_with_a_visible_lobe():
    """Brushed-metal's surround (ρs 0.05) must not hide how well the disc's lobe is resolved."""
    from pipeline.demo import VISIBLE_LOBE_RHO_S, parameter_errors

    gt = _maps()
    shiny = np.zeros(gt.shape, bool)
    shiny[: gt.shape[0] // 3] = True  # a third of the texels shiny, the rest barely specular
    rho_s = np.where(shiny[..., None], 0.6, 0.05).astype(np.float32) * np.ones(3, np.float32)
    gt = replace(gt, rho_s=rho_s)
    # the fit doubles the roughness where the lobe is faint and gets it right where it shows
    fit = replace(gt, alpha_x=np.where(shiny, gt.alpha_x, 2 * gt.alpha_x),
                  alpha_y=np.where(shiny, gt.alpha_y, 2 * gt.alpha_y))
    err = parameter_errors(gt, fit, np.ones(gt.shape, bool))
    assert err["roughness_rel_error_median"] == pytest.approx(1.0, abs=1e-5)
    assert err["roughness_rel_error_median_visible_lobe"] == pytest.approx(0.0, abs=1e-6)
    assert err["visible_lobe_texels"] == int(shiny.sum()) and 0.05 < VISIBLE_LOBE_RHO_S <= 0.6
    matte = parameter_errors(replace(gt, rho_s=np.zeros_like(rho_s)), fit, np.ones(gt.shape, bool))
    assert matte["roughness_rel_error_median_visible_lobe"] is None and matte["visible_lobe_texels"] == 0


def test_comparison_image_layout():
    from pipeline.demo import comparison_image

    a = np.zeros((10, 16, 3))
    b = np.full((10, 16, 3), 0.5)
    img = comparison_image([("one", a, a, b), ("two", b, a, b)])
    assert img.dtype == np.uint8 and img.ndim == 3
    assert img.shape[1] > 5 * 16 * 8 and img.shape[0] > 2 * 10 * 8  # five columns, upscaled cells


def test_metrics_behave():
    from pipeline.maps.metrics import compare_renders, psnr, ssim

    rng = np.random.default_rng(0)
    a = rng.uniform(0, 1, (32, 32, 3))
    assert psnr(a, a) == float("inf") and ssim(a, a) == pytest.approx(1.0)
    noisy = np.clip(a + rng.normal(0, 0.01, a.shape), 0, 1)
    assert 38 < psnr(a, noisy) < 42  # sigma 0.01 -> about 40 dB
    assert ssim(a, noisy) < 1 and ssim(a, rng.uniform(0, 1, a.shape)) < 0.2
    assert compare_renders(a, a * 0.5)["psnr_db"] < 20
    with pytest.raises(LumistageError):
        psnr(a, a[:4])


def test_read_report_checks_format(tmp_path):
    from pipeline.demo import read_report

    (tmp_path / "report.json").write_text(json.dumps({"format": "other", "version": 1}))
    with pytest.raises(LumistageError, match="format"):
        read_report(tmp_path / "report.json")
    with pytest.raises(LumistageError, match="no demo report"):
        read_report(tmp_path / "missing.json")


@pytest.mark.slow
def test_tiny_demo_end_to_end(tmp_path, mini_rig):
    from pipeline.demo import NOVEL_RENDERS, read_report, run_demo_steps
    from pipeline.physics.rig import rig_from_dict

    src = json.loads(json.dumps(mini_rig.source))
    src["name"] = "mini-top"
    top = next(b for b in src["boards"] if b["name"] == "top")
    # every other LED of the top board (48 LEDs): a subset of the rig, and a short OLAT capture
    top.update(columns=top["columns"] // 2, rows=top["rows"] // 2, pitch=[2 * p for p in top["pitch"]])
    src["boards"] = [top]
    stages = [ev.stage for ev in run_demo_steps(tmp_path / "demo", "glossy-checker", resolution=8, binning=8,
                                                renders=NOVEL_RENDERS[::2],
                                                olat_rig=rig_from_dict(src, "mini-top"))]
    assert stages[-1] == "done"
    assert stages.index("capture") < stages.index("reconstruct") < stages.index("olat-capture")
    rep = read_report(tmp_path / "demo" / "report.json")
    assert len(rep["renders"]) == 2 and len(rep["olat"]["renders"]) == 2
    for r in rep["renders"] + rep["olat"]["renders"]:
        assert np.isfinite(r["psnr_db"]) and -1 <= r["ssim"] <= 1
    assert rep["psnr_db_mean"] == pytest.approx(np.mean([r["psnr_db"] for r in rep["renders"]]))
    assert set(rep["parameter_errors"]) == {"reconstruction", "olat"}
    assert rep["seconds"]["total"] > 0 and rep["num_patterns"] == 16
    for name in ("session", "maps", "olat-session", "olat-maps"):
        assert (tmp_path / "demo" / name).is_dir()
    assert (tmp_path / "demo" / "comparison.png").stat().st_size > 1000
    val = rep["validation"]  # scored against the session's held-out photographs, no ground truth
    assert val["photographs"] == 8 and set(val) >= {"reconstruction", "olat"}
    for key in ("reconstruction", "olat"):
        assert np.isfinite(val[key]["psnr_db_mean"]) and len(val[key]["per_photograph"]) == 8
    assert (tmp_path / "demo" / "maps" / "validation.json").exists()
    assert "validate" in stages


def test_cli_defaults_match_the_pipeline():
    import app.cli.cmd_demo as cmd_demo
    import app.cli.cmd_reconstruct as cmd_rec
    import pipeline.demo as demo
    import pipeline.reconstruct as rec

    assert (cmd_demo.DEFAULT_SAMPLE, cmd_demo.DEFAULT_RESOLUTION, cmd_demo.DEFAULT_BINNING) == (
        demo.DEFAULT_SAMPLE, demo.DEFAULT_RESOLUTION, demo.DEFAULT_BINNING)
    assert cmd_rec.DEFAULT_CHUNK_PIXELS == rec.DEFAULT_CHUNK_PIXELS
    assert (cmd_rec.DECODE_MODES, cmd_rec.DEFAULT_DECODE) == (rec.DECODE_MODES, rec.DEFAULT_DECODE)


def test_snapshot_model_copies_and_verifies(tmp_path):
    from pipeline.demo import snapshot_model
    from pipeline.ldae.modelio import load_model

    dest = snapshot_model("mini-16", tmp_path / "model")
    copy = load_model(dest)
    assert copy.path == dest and copy.num_patterns == 16
    assert snapshot_model("mini-16", dest) == dest  # kept, not copied again
    (dest / "weights.safetensors").write_bytes(b"broken")
    with pytest.raises(LumistageError):
        snapshot_model("mini-16", dest)


def test_the_flat_field_lights_a_large_rig_dimmer():
    """Every LED of kang2018 at 255 saturated every pixel of the flat-field photographs even at
    the camera's shortest exposure (the demo then stopped): its LEDs light so that the sample
    centre gets the irradiance mini's all-on patterns give it."""
    import numpy as np

    from pipeline.calibration.radiometric import diffuse_basis
    from pipeline.demo import FLAT_FIELD_IRRADIANCE, flat_field_level
    from pipeline.physics.rig import load_rig

    assert flat_field_level(load_rig("mini")) == 255
    kang = load_rig("kang2018")
    level = flat_field_level(kang)
    irradiance = level / 255 * float(diffuse_basis(kang, np.zeros((1, 3))).sum())
    assert 1 <= level < 64 and 0.9 * FLAT_FIELD_IRRADIANCE < irradiance <= FLAT_FIELD_IRRADIANCE
