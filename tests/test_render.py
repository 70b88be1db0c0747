"""pipeline.maps.render against an independent float64 evaluation and the lumitexel renderer."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from pipeline.errors import LumistageError
from pipeline.maps.render import (
    DiskLight,
    PointLight,
    default_power,
    disk_offsets,
    display_image,
    parse_light,
    render_maps,
)
from pipeline.maps.svbrdf import SvbrdfMaps
from pipeline.physics.lumitexel import RigTensors, render_lumitexels


def random_maps(h: int, w: int, seed: int = 0, extent: float = 60.0) -> SvbrdfMaps:
    """Random but plausible maps: normals within 50 deg of +z, α in the training range."""
    rng = np.random.default_rng(seed)
    theta = rng.uniform(0, np.radians(50), (h, w))
    phi = rng.uniform(0, 2 * np.pi, (h, w))
    n = np.stack([np.sin(theta) * np.cos(phi), np.sin(theta) * np.sin(phi), np.cos(theta)], -1)
    a = rng.normal(size=(h, w, 3))
    t = a - np.sum(a * n, -1, keepdims=True) * n
    t /= np.linalg.norm(t, axis=-1, keepdims=True)
    return SvbrdfMaps(
        normal=n.astype(np.float32), tangent=t.astype(np.float32),
        alpha_x=np.exp(rng.uniform(np.log(0.03), np.log(0.5), (h, w))).astype(np.float32),
        alpha_y=np.exp(rng.uniform(np.log(0.03), np.log(0.5), (h, w))).astype(np.float32),
        rho_d=rng.uniform(0, 1, (h, w, 3)).astype(np.float32),
        rho_s=rng.uniform(0, 1, (h, w, 3)).astype(np.float32),
        extent_mm=(-extent, -extent * h / w, extent, extent * h / w))


def reference_radiance(maps: SvbrdfMaps, points, view) -> np.ndarray:
    """Texel by texel in float64 numpy, written from the formulas, not from pipeline.physics.brdf."""
    h, w = maps.shape
    pos = maps.positions()
    out = np.zeros((h, w, 3))
    for r in range(h):
        for c in range(w):
            n = maps.normal[r, c].astype(float)
            n /= np.linalg.norm(n)
            t = maps.tangent[r, c].astype(float)
            t -= t.dot(n) * n
            t /= np.linalg.norm(t)
            b = np.cross(n, t)
            ax, ay = float(maps.alpha_x[r, c]), float(maps.alpha_y[r, c])
            p = pos[r, c]
            vo = np.asarray(view, float) - p
            vo /= np.linalg.norm(vo)
            wo = np.array([vo @ t, vo @ b, vo @ n])
            for k in range(points.positions.shape[0]):
                d = points.positions[k] - p
                dist2 = d @ d
                vi = d / math.sqrt(dist2)
                wi = np.array([vi @ t, vi @ b, vi @ n])
                if wi[2] <= 0 or wo[2] <= 0:
                    continue
                cos_l = 1.0 if points.normals is None else max(0.0, -(vi @ points.normals[k]))
                hv = (wi + wo) / np.linalg.norm(wi + wo)
                dd = 1 / (math.pi * ax * ay * ((hv[0] / ax) ** 2 + (hv[1] / ay) ** 2 + hv[2] ** 2) ** 2)

                def g1(v, ax=ax, ay=ay):
                    a2 = ((ax * v[0]) ** 2 + (ay * v[1]) ** 2) / v[2] ** 2
                    return 2 / (1 + math.sqrt(1 + a2))

                f = 0.04 + 0.96 * (1 - max(0.0, wi @ hv)) ** 5
                spec = dd * f * g1(wi) * g1(wo) / (4 * wi[2] * wo[2])
                brdf = maps.rho_d[r, c] / math.pi + maps.rho_s[r, c] * spec
                out[r, c] += points.powers[k] * brdf * wi[2] * cos_l / dist2
    return out


@pytest.mark.parametrize("light", [
    PointLight((30.0, -40.0, 150.0), 2.0e5),
    PointLight((-80.0, 60.0, 90.0), None, (0.5, -0.3, -1.0)),
    DiskLight((60.0, 20.0, 160.0), 40.0, 3.0e5),
])
def test_matches_independent_float64(light):
    maps = random_maps(5, 7, seed=1)
    view = (10.0, -180.0, 210.0)
    ref = reference_radiance(maps, light.points(), view)
    got = render_maps(maps, light, view, dtype=torch.float64)
    np.testing.assert_allclose(got, ref, rtol=2e-6, atol=1e-9 * ref.max())
    got32 = render_maps(maps, light, view, chunk_texels=4)  # float32, several chunks
    assert got32.dtype == np.float32 and got32.shape == (5, 7, 3)
    np.testing.assert_allclose(got32, ref, rtol=2e-3, atol=1e-5 * ref.max())


def test_point_light_at_led_equals_lumitexel(mini_rig):
    maps = random_maps(4, 6, seed=2)
    flat = maps.flat()
    rig_t = RigTensors.from_rig(mini_rig, dtype=torch.float64)
    f64 = {k: torch.as_tensor(np.asarray(v, np.float64)) for k, v in flat.items()}
    view = tuple(mini_rig.camera.position)
    for led in (5, 200, 333, 601):
        light = PointLight(tuple(mini_rig.positions[led]), float(mini_rig.power[led]),
                           tuple(mini_rig.normals[led]))
        img = render_maps(maps, light, view, dtype=torch.float64).reshape(-1, 3)
        for ch in range(3):
            m = render_lumitexels(rig_t.select([led]), f64["position"], f64["normal"], f64["tangent"],
                                  f64["rho_d"][:, ch], f64["rho_s"][:, ch], f64["alpha_x"], f64["alpha_y"])
            np.testing.assert_allclose(img[:, ch], m[:, 0].numpy(), rtol=3e-7, atol=1e-12)  # float32 out


def test_small_disk_tends_to_point_light_and_scales_with_power():
    maps = random_maps(4, 4, seed=3)
    view = (0.0, -200.0, 200.0)
    c = (20.0, 10.0, 180.0)
    normal = tuple(-np.asarray(c) / np.linalg.norm(c))
    point = render_maps(maps, PointLight(c, 1e5, normal), view, dtype=torch.float64)
    tiny = render_maps(maps, DiskLight(c, 0.01, 1e5), view, dtype=torch.float64)
    np.testing.assert_allclose(tiny, point, rtol=1e-3)
    double = render_maps(maps, DiskLight(c, 30.0, 2e5), view, dtype=torch.float64)
    single = render_maps(maps, DiskLight(c, 30.0, 1e5), view, dtype=torch.float64)
    np.testing.assert_allclose(double, 2 * single, rtol=1e-6)
    assert not np.allclose(single, tiny, rtol=1e-3)  # a wide disk does differ


def test_disk_offsets_are_equal_area_strata():
    pts = disk_offsets()
    assert pts.shape == (64, 2)
    r = np.linalg.norm(pts, axis=1)
    assert r.max() < 1
    # equal-area cells: the fraction of points within radius k/R is the area fraction (k/R)²
    for k in range(1, 4):
        assert np.mean(r < k / 4) == pytest.approx((k / 4) ** 2)
    np.testing.assert_allclose(pts.mean(axis=0), 0, atol=1e-12)


def test_default_power_makes_white_lambertian_one():
    h = w = 1
    maps = SvbrdfMaps(np.array([[[0, 0, 1.0]]]), np.array([[[1.0, 0, 0]]]), np.full((h, w), 0.1),
                      np.full((h, w), 0.1), np.ones((h, w, 3)), np.zeros((h, w, 3)),
                      extent_mm=(-1e-3, -1e-3, 1e-3, 1e-3))
    light = PointLight((50.0, -30.0, 120.0))
    assert light.points().powers[0] == pytest.approx(default_power(np.array([50.0, -30, 120])))
    np.testing.assert_allclose(render_maps(maps, light, (0, -200, 200), dtype=torch.float64), 1.0,
                               rtol=1e-6)


def test_mask_zeroes_texels():
    maps = random_maps(3, 3)
    maps.mask = np.ones((3, 3), bool)
    maps.mask[1, 2] = False
    img = render_maps(maps, PointLight((0, 0, 150.0)), (0, -200, 200))
    assert np.all(img[1, 2] == 0) and np.all(img[maps.mask].sum(-1) > 0)


def test_parse_light_and_errors():
    p = parse_light("point:1,2,3")
    assert isinstance(p, PointLight) and p.position == (1, 2, 3) and p.power is None
    d = parse_light("disk:0,0,100,25,5e4")
    assert isinstance(d, DiskLight) and d.radius == 25 and d.power == 5e4
    for bad in ("point:1,2", "disk:1,2,3", "spot:1,2,3", "point:a,b,c"):
        with pytest.raises(LumistageError):
            parse_light(bad)
    with pytest.raises(LumistageError, match="radius"):
        render_maps(random_maps(2, 2), DiskLight((0, 0, 100.0), -1.0), (0, 0, 100))


def test_display_image_is_srgb():
    img = display_image(np.array([[[0.0, 0.5, 2.0]]]), exposure_stops=1.0)
    assert img.tolist() == [[[0, 255, 255]]]
    assert display_image(np.array([[[0.2159]]]))[0, 0, 0] == 128  # sRGB mid grey


def test_render_command_writes_exr_and_png(tmp_path, capsys):
    from app.cli.main import main
    from pipeline.exr import read_exr
    from pipeline.maps.svbrdf import save_maps

    maps = random_maps(6, 8, seed=4)
    save_maps(maps, tmp_path / "maps", previews=False)
    assert main(["render", str(tmp_path / "maps"), "--light", "disk:20,-10,150,30", "--view",
                 "0,-150,220", "--out", str(tmp_path / "r.exr")]) == 0
    img = read_exr(tmp_path / "r.exr")
    expect = render_maps(maps, DiskLight((20.0, -10.0, 150.0), 30.0), (0, -150, 220))
    np.testing.assert_allclose(img, expect, rtol=1e-6)
    assert main(["render", str(tmp_path / "maps"), "--light", "point:0,0,100", "--out",
                 str(tmp_path / "r.png"), "--exposure", "-1"]) == 0
    assert (tmp_path / "r.png").stat().st_size > 0
    assert main(["render", str(tmp_path / "maps"), "--light", "point:0,0", "--out",
                 str(tmp_path / "x.png")]) == 1
    assert "point:X,Y,Z" in capsys.readouterr().err
    assert main(["render", str(tmp_path / "nope"), "--light", "point:0,0,1", "--out",
                 str(tmp_path / "x.png")]) == 1
