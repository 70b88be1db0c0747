"""A fit over an image grid becomes a maps folder (pipeline.maps.svbrdf format) and reads back."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from pipeline.errors import LumistageError
from pipeline.fit import FitFlags, fit_lumitexels
from pipeline.fit.maps import maps_to_points, result_to_maps
from pipeline.maps.svbrdf import SvbrdfMaps, load_maps, preview_images, save_maps
from pipeline.physics.lumitexel import RigTensors, render_lumitexels


def _truth(h: int = 6, w: int = 8) -> SvbrdfMaps:
    """Left half: rough, red diffuse; right half: glossy, anisotropic along y, bluish."""
    left = np.arange(w) < w // 2
    normal = np.zeros((h, w, 3))
    normal[..., 0] = np.where(left, 0.1, -0.15)
    normal[..., 1] = np.linspace(-0.1, 0.1, h)[:, None]
    normal[..., 2] = 1.0
    normal /= np.linalg.norm(normal, axis=-1, keepdims=True)
    tangent = np.cross(normal, [1.0, 0.0, 0.0])  # ⟂ n, roughly along -y
    tangent /= np.linalg.norm(tangent, axis=-1, keepdims=True)
    rho_d = np.where(left[None, :, None], [0.7, 0.2, 0.1], [0.1, 0.15, 0.3]) * np.ones((h, w, 3))
    rho_s = np.where(left[None, :, None], [0.2, 0.2, 0.2], [0.6, 0.6, 0.8]) * np.ones((h, w, 3))
    ax = np.where(left, 0.3, 0.25) * np.ones((h, w))
    ay = np.where(left, 0.3, 0.06) * np.ones((h, w))
    return SvbrdfMaps(normal, tangent, ax, ay, rho_d, rho_s, (-30.0, -20.0, 30.0, 20.0))


def _render_rgb(rig, maps: SvbrdfMaps) -> tuple[np.ndarray, np.ndarray]:
    f = {k: torch.as_tensor(v, dtype=torch.float64) for k, v in maps.flat().items()}
    rt = RigTensors.from_rig(rig, dtype=torch.float64)
    rgb = torch.stack([render_lumitexels(rt, f["position"], f["normal"], f["tangent"], f["rho_d"][:, k],
                                         f["rho_s"][:, k], f["alpha_x"], f["alpha_y"]) for k in range(3)],
                      dim=1)
    return rgb.numpy().astype(np.float32), f["position"].numpy().astype(np.float32)


def test_fit_to_maps_round_trip(tmp_path: Path, mini_rig) -> None:
    truth = _truth()
    rgb, pos = _render_rgb(mini_rig, truth)
    result = fit_lumitexels(mini_rig, rgb, pos)
    maps = result_to_maps(result, truth.shape, truth.extent_mm, metadata={"source": "test"})
    np.testing.assert_allclose(maps.rho_d, truth.rho_d, atol=5e-3)
    np.testing.assert_allclose(maps.rho_s, truth.rho_s, atol=5e-3)
    assert np.all(np.sum(maps.normal * truth.normal, axis=-1) > np.cos(np.radians(0.5)))
    right = np.s_[:, 4:]
    np.testing.assert_allclose(maps.alpha_x[right], 0.25, rtol=0.03)
    np.testing.assert_allclose(maps.alpha_y[right], 0.06, rtol=0.03)
    assert np.all(np.abs(np.sum(maps.tangent[right] * truth.tangent[right], axis=-1)) > 0.999)
    folder = save_maps(maps, tmp_path / "maps")
    back = load_maps(folder)
    np.testing.assert_allclose(back.normal, maps.normal, atol=1e-6)
    np.testing.assert_array_equal(back.flags, maps.flags)
    np.testing.assert_allclose(back.residual, maps.residual, rtol=1e-6)
    assert back.metadata == {"source": "test"}
    for name in ("normal", "tangent", "alpha", "rho_d", "rho_s"):
        assert (folder / f"{name}.png").exists()
    doc = json.loads((folder / "maps.json").read_text())
    assert doc["format"] == "lumistage-maps" and doc["size"] == [8, 6]


def test_masked_grid_and_defaults(mini_rig) -> None:
    truth = _truth(4, 4)
    mask = np.zeros((4, 4), bool)
    mask[1:3, 1:4] = True
    rgb, pos = _render_rgb(mini_rig, truth)
    sel = mask.reshape(-1)
    result = fit_lumitexels(mini_rig, rgb[sel], pos[sel])
    maps = result_to_maps(result, (4, 4), truth.extent_mm, mask=mask)
    assert maps.mask is not None and np.array_equal(maps.mask, mask)
    assert np.all(maps.flags[~mask] == FitFlags.DARK)
    np.testing.assert_array_equal(maps.normal[~mask], np.tile([0.0, 0.0, 1.0], (int((~mask).sum()), 1)))
    pts, _m2 = maps_to_points(maps)
    np.testing.assert_allclose(pts, pos[sel], atol=1e-5)
    with pytest.raises(LumistageError, match="6 texels"):
        result_to_maps(result.take(slice(0, 5)), (4, 4), truth.extent_mm, mask=mask)


def test_previews_follow_fig13_conventions() -> None:
    maps = _truth(2, 2)
    img = preview_images(maps)
    expect = np.round(np.clip((maps.normal + 1) / 2, 0, 1) * 255)
    np.testing.assert_array_equal(img["normal"], expect.astype(np.uint8))
    assert img["alpha"][0, 0, 0] == round(0.3 / 0.5 * 255) and img["alpha"][0, 0, 2] == 0
