"""Built-in samples: valid maps, parameter ranges, the structure each one promises."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.acquisition.samples import (
    SAMPLE_NAMES,
    TARGET_NAMES,
    builtin_sample,
    colorchecker_patch_centers,
    colorchecker_reference,
    load_sample,
)
from pipeline.errors import LumistageError
from pipeline.maps.svbrdf import save_maps


@pytest.mark.parametrize("name", SAMPLE_NAMES + TARGET_NAMES)
def test_sample_is_valid(name):
    m = builtin_sample(name, 64)
    m.validate()
    assert m.shape == (64, 64)
    assert m.extent_mm == (-60.0, -60.0, 60.0, 60.0)
    assert m.alpha_x.min() >= 0.006 and m.alpha_x.max() <= 0.5
    assert m.alpha_y.min() >= 0.006 and m.alpha_y.max() <= 0.5
    for a in (m.rho_d, m.rho_s):
        assert a.min() >= 0 and a.max() <= 1
    np.testing.assert_allclose(np.linalg.norm(m.normal, axis=-1), 1, atol=1e-5)
    np.testing.assert_allclose(np.linalg.norm(m.tangent, axis=-1), 1, atol=1e-5)
    assert np.abs(np.sum(m.normal * m.tangent, axis=-1)).max() < 1e-5
    assert m.normal[..., 2].min() > 0


def test_brushed_metal_tangent_is_circumferential():
    m = builtin_sample("brushed-metal", 64)
    pos = m.positions()[..., :2]
    r = np.linalg.norm(pos, axis=-1)
    disc = (r < 48) & (r > 5)
    radial = np.abs(np.sum(m.tangent[..., :2] * pos, axis=-1)) / np.maximum(r, 1e-9)
    assert radial[disc].max() < 1e-5
    assert np.all(m.alpha_x[disc] < m.alpha_y[disc])  # anisotropic: smooth along the grooves


def test_woven_fabric_alternates_tangents():
    m = builtin_sample("woven-fabric", 120)  # 1 mm texels, 4 mm cells
    tx = np.abs(m.tangent[..., 0]) > 0.9
    assert 0.4 < tx.mean() < 0.6
    assert tx[2, 2] != tx[2, 6]  # neighbouring cells differ


def test_leather_has_bumps_checker_has_two_materials():
    leather = builtin_sample("leather", 64)
    tilt = np.degrees(np.arccos(leather.normal[..., 2]))
    assert tilt.max() > 5
    checker = builtin_sample("glossy-checker", 64)
    assert len(np.unique(checker.rho_d[..., 1].round(4))) == 2


def test_colorchecker_layout_and_reference():
    ref = colorchecker_reference()
    assert ref.shape == (24, 3) and ref.min() > 0 and ref.max() < 1
    # neutral series gets darker from white to black
    assert np.all(np.diff(ref[18:, 1]) < 0)
    m = builtin_sample("colorchecker", 240)  # 0.5 mm texels
    centres = colorchecker_patch_centers()
    x0, _, _, y1 = m.extent_mm
    cols = ((centres[:, 0] - x0) / 0.5).astype(int)
    rows = ((y1 - centres[:, 1]) / 0.5).astype(int)
    np.testing.assert_allclose(m.rho_d[rows, cols], ref, atol=1e-6)


def test_load_sample_from_folder_and_errors(tmp_path):
    m = builtin_sample("leather", 32)
    save_maps(m, tmp_path / "maps", previews=False)
    back = load_sample(tmp_path / "maps")
    np.testing.assert_allclose(back.rho_d, m.rho_d)
    with pytest.raises(LumistageError, match="neither a built-in sample"):
        load_sample(tmp_path / "nothing")
    with pytest.raises(LumistageError, match="no built-in sample"):
        builtin_sample("velvet")


def test_virtual_samples_are_as_fine_as_the_binned_camera_sees():
    """A texel per ~1.5 binned pixels on the plane, from the rig's own camera: the 2736 px
    kang2018 camera at binning 16 sees 64 texels across (the old mini rule gave it 8)."""
    from pipeline.acquisition.geometry import PinholeCamera
    from pipeline.acquisition.samples import texels_seen_by
    from pipeline.physics.rig import load_rig

    mini, kang = load_rig("mini").camera, load_rig("kang2018").camera
    assert [texels_seen_by(mini, b) for b in (1, 2, 4, 8)] == [96, 48, 24, 12]
    assert texels_seen_by(kang, 16) == 64 and texels_seen_by(kang, 20) == 51
    assert texels_seen_by(kang, 1) == 256  # bounded
    assert texels_seen_by(mini, 64) == 8  # at least a few texels
    # a camera model as well as a rig's camera, and a finer sensor sees finer texels
    model = PinholeCamera.from_rig(kang)
    assert texels_seen_by(model, 16) == 64
    assert texels_seen_by(model.resized(model.width // 2, model.height // 2), 16) == 32
