"""Round trips: exported files read back and rendered (pipeline.maps.render.render_maps) match the source.

Tolerances (docs/export.md): relative RMSE over five light/view setups, and the worst
peak-relative error. 16-bit PNGs (glTF, texture-set PNGs) quantise; EXRs are exact.
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from test_export_fixtures import flat_isotropic_grey, varied_maps

from app.cli.main import main
from pipeline.export import export_maps
from pipeline.export.measure import measure_export
from pipeline.maps.svbrdf import save_maps

PNG16_RMSE, PNG16_PEAK = 0.005, 0.01
EXACT = 1e-5


@pytest.fixture(scope="module")
def maps():
    return varied_maps()


@pytest.mark.parametrize(("fmt", "name", "key", "rmse", "peak"), [
    ("gltf", "s.glb", "roundtrip", PNG16_RMSE, PNG16_PEAK),
    ("gltf", "s.gltf", "roundtrip", PNG16_RMSE, PNG16_PEAK),
    ("mtlx", "s.mtlx", "roundtrip", EXACT, EXACT),
    ("textures", "tex", "roundtrip_exr", EXACT, EXACT),
    ("textures", "tex", "roundtrip_png", PNG16_RMSE, PNG16_PEAK),
])
def test_roundtrip_renders_the_same_image(tmp_path: Path, maps, fmt, name, key, rmse, peak) -> None:
    out = tmp_path / name
    export_maps(maps, fmt, out)
    err = measure_export(maps, fmt, out)[key]
    assert err["rel_rmse"] < rmse and err["peak_rel_max"] < peak, err


def test_eight_bit_png_costs_more_than_sixteen(tmp_path: Path, maps) -> None:
    errs = {}
    for bits in (8, 16):
        out = tmp_path / f"b{bits}.glb"
        export_maps(maps, "gltf", out, png_bits=bits)
        errs[bits] = measure_export(maps, "gltf", out)["roundtrip"]["rel_rmse"]
    assert errs[16] < errs[8] / 4 and errs[8] < 0.05, errs


def test_specular_above_one_keeps_f0_in_gltf_and_loses_only_f90(tmp_path: Path, maps) -> None:
    """ρs > 1 (reconstructions reach 2): F0 survives through specularColorFactor > 1; F90 is
    capped at 1, so glTF's own BRDF drifts further from Lumistage's than for ρs ≤ 1."""
    bright = replace(maps, rho_s=maps.rho_s * 3.0)
    export_maps(bright, "gltf", tmp_path / "b.glb")
    err = measure_export(bright, "gltf", tmp_path / "b.glb")
    assert err["roundtrip"]["rel_rmse"] < PNG16_RMSE, err
    export_maps(maps, "gltf", tmp_path / "m.glb")
    plain = measure_export(maps, "gltf", tmp_path / "m.glb")
    assert err["target"]["rel_rmse"] > 1.5 * plain["target"]["rel_rmse"], (err, plain)


def test_what_gltf_cannot_represent_shows_in_the_roundtrip(tmp_path: Path, maps) -> None:
    """ρd above 1 is clipped (base colour ≤ 1): the check reports it; MaterialX keeps it."""
    bright = replace(maps, rho_d=maps.rho_d * 3.0)
    export_maps(bright, "gltf", tmp_path / "b.glb")
    assert measure_export(bright, "gltf", tmp_path / "b.glb")["roundtrip"]["rel_rmse"] > 0.05
    export_maps(bright, "mtlx", tmp_path / "b.mtlx")
    assert measure_export(bright, "mtlx", tmp_path / "b.mtlx")["roundtrip"]["rel_rmse"] < EXACT


def test_materialx_anisotropy_clamp_shows_in_the_roundtrip(tmp_path: Path) -> None:
    """MaterialX clamps specular_anisotropy at 0.98 (αmax / αmin ≤ 50); Lumistage fits allow 83."""
    m = varied_maps(max_ratio=40.0)
    h, w = m.shape
    extreme = replace(m, alpha_x=np.full((h, w), 0.5, np.float32), alpha_y=np.full((h, w), 0.006, np.float32))
    export_maps(extreme, "mtlx", tmp_path / "x.mtlx")
    assert measure_export(extreme, "mtlx", tmp_path / "x.mtlx")["roundtrip"]["rel_rmse"] > 0.01


def test_gltf_brdf_is_close_where_it_can_represent_the_material(tmp_path: Path, maps) -> None:
    """glTF's own BRDF (height-correlated Smith, diffuse weighted by 1 - F) on a flat, isotropic,
    grey-specular material: a few per cent from Lumistage's."""
    m = flat_isotropic_grey(maps)
    export_maps(m, "gltf", tmp_path / "f.glb")
    err = measure_export(m, "gltf", tmp_path / "f.glb")
    assert err["target"]["rel_rmse"] < 0.02 and err["target"]["peak_rel_max"] < 0.06, err
    assert err["target_geometric_frame"]["rel_rmse"] < 0.02  # flat: both frames agree


def test_cli_export_and_check(tmp_path: Path, maps, capsys) -> None:
    folder = save_maps(maps, tmp_path / "maps", previews=False)
    assert main(["export", str(folder), "--format", "gltf", "--out", str(tmp_path / "o.glb"), "--check"]) == 0
    text = capsys.readouterr().out
    assert "wrote" in text and "roundtrip" in text and "target" in text
    assert main(["export", str(folder), "--format", "textures", "--out", str(tmp_path / "t"), "--json"]) == 0
    assert (tmp_path / "t" / "textures.json").exists()
    capsys.readouterr()
    assert main(["export", str(folder), "--format", "mtlx", "--out", str(tmp_path / "o.gltf")]) == 1
    err = capsys.readouterr().err
    assert err.startswith("lumistage: error:") and "must end in .mtlx" in err and err.count("\n") == 1
    missing = str(tmp_path / "nothing")
    assert main(["export", missing, "--format", "gltf", "--out", str(tmp_path / "n.glb")]) == 1
    assert "neither a built-in sample" in capsys.readouterr().err
