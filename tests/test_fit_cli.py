"""``lumistage fit`` and ``lumistage bench fit``, and the params file they write."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from app.cli.main import main
from pipeline.errors import FileFormatError
from pipeline.fit import fit_lumitexels
from pipeline.fit.io import PARAMS_FORMAT, load_params, save_params
from pipeline.fit.synthetic import synthetic_set


@pytest.fixture(scope="module")
def mini_data(mini_rig):
    return synthetic_set(mini_rig, 24, seed=21)


def _write(tmp_path: Path, lum: np.ndarray, pos: np.ndarray) -> tuple[str, str]:
    lp, pp = tmp_path / "L.npy", tmp_path / "P.npy"
    np.save(lp, lum)
    np.save(pp, pos)
    return str(lp), str(pp)


def test_fit_command_writes_params(tmp_path: Path, mini_rig, mini_data,
                                   capsys: pytest.CaptureFixture[str]) -> None:
    lp, pp = _write(tmp_path, mini_data.lumitexels, mini_data.positions)
    out = tmp_path / "sub" / "params.npz"
    assert main(["fit", "--rig", "mini", "--lumitexels", lp, "--positions", pp, "--out", str(out)]) == 0
    assert "24 points" in capsys.readouterr().out
    result, meta = load_params(out)
    assert meta["rig_name"] == "mini" and meta["rig_hash"] == mini_rig.hash
    direct = fit_lumitexels(mini_rig, mini_data.lumitexels, mini_data.positions)
    # the same fit to the last float32 bits that LM's stopping lets show: the compiled kernels
    # round differently with where the arrays lie (docs/distributed.md); one point's normal
    # came out 2e-5 apart in a bare fresh-clone run (session 11), a wrong input moves it by far more
    np.testing.assert_allclose(result.normal, direct.normal, atol=1e-4)
    np.testing.assert_array_equal(result.flags, direct.flags)
    with np.load(out) as z:
        assert set(z.files) >= {"normal", "tangent", "alpha_x", "alpha_y", "rho_d", "rho_s",
                                "residual", "flags", "format", "version"}
        assert z["rho_d"].shape == (24, 3) and z["flags"].dtype == np.uint32


def test_fit_command_rgb(tmp_path: Path, mini_data) -> None:
    rgb = np.stack([mini_data.lumitexels * k for k in (1.0, 0.5, 0.25)], axis=1)
    lp, pp = _write(tmp_path, rgb, mini_data.positions)
    out = tmp_path / "p.npz"
    assert main(["fit", "--rig", "mini", "--lumitexels", lp, "--positions", pp, "--out", str(out)]) == 0
    r, _ = load_params(out)
    lit = mini_data.visible & (r.rho_d[:, 0] > 0.05)
    np.testing.assert_allclose(r.rho_d[lit, 1] / r.rho_d[lit, 0], 0.5, rtol=1e-3)


@pytest.mark.parametrize("case, message", [
    ("wrong_c", "has 640 LEDs"),
    ("nan", "NaN"),
    ("shape", "(N, c) grey or (N, 3, c) RGB"),
    ("count", "positions: 23 points"),
    ("text", "numeric"),
    ("missing", "file not found"),
])
def test_fit_command_rejects_bad_input(tmp_path: Path, mini_data, case: str, message: str,
                                       capsys: pytest.CaptureFixture[str]) -> None:
    lum, pos = mini_data.lumitexels.copy(), mini_data.positions.copy()
    if case == "wrong_c":
        lum = lum[:, :600]
    elif case == "nan":
        lum[3, 7] = np.nan
    elif case == "shape":
        lum = lum.reshape(24, 2, 320)
    elif case == "count":
        pos = pos[:23]
    elif case == "text":
        lum = np.array(["a", "b"])
    lp, pp = _write(tmp_path, lum, pos)
    if case == "missing":
        lp = str(tmp_path / "nope.npy")
    out = tmp_path / "params.npz"
    assert main(["fit", "--rig", "mini", "--lumitexels", lp, "--positions", pp, "--out", str(out)]) == 1
    err = capsys.readouterr().err
    assert err.startswith("lumistage: error:") and message in err and err.count("\n") == 1
    assert not out.exists()


def test_params_file_validation(tmp_path: Path, mini_rig, mini_data) -> None:
    r = fit_lumitexels(mini_rig, mini_data.lumitexels[:5], mini_data.positions[:5])
    p = save_params(r, tmp_path / "a.npz", "mini", mini_rig.hash)
    back, _ = load_params(p)
    for k, v in r.arrays().items():
        np.testing.assert_array_equal(getattr(back, k), v)
    arrays = {k: v for k, v in r.arrays().items()}
    np.savez(tmp_path / "b.npz", format=np.array("other"), version=np.array(1), **arrays)
    with pytest.raises(FileFormatError, match="format"):
        load_params(tmp_path / "b.npz")
    arrays.pop("residual")
    np.savez(tmp_path / "c.npz", format=np.array(PARAMS_FORMAT), version=np.array(1), **arrays)
    with pytest.raises(FileFormatError, match="residual: is missing"):
        load_params(tmp_path / "c.npz")
    (tmp_path / "d.npz").write_text("not a zip")
    with pytest.raises(FileFormatError, match=r"d\.npz"):
        load_params(tmp_path / "d.npz")


def test_bench_fit_prints_figures(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["bench", "fit", "--rig", "mini", "--points", "12", "--scipy-points", "2",
                 "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    for key in ("batched_points_per_s", "scipy_points_per_s", "speedup"):
        assert report[key] > 0
    assert report["points"] == 12 and report["scipy_points"] == 2
    for side in ("batched", "scipy"):
        assert {"median_normal_deg", "median_alpha_rel", "median_residual"} <= set(report[side])
