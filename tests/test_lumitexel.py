"""The lumitexel renderer (Eq. 1, 4) against a slow reference and physical behaviour."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch
from hypothesis import example, given, settings
from hypothesis import strategies as st

from app.cli.main import main
from pipeline.physics.lumitexel import RigTensors, render_lumitexels
from pipeline.physics.rig import rig_from_dict
from pipeline.resources import resource_path

F0 = 0.04


def reference_lumitexel(rig, p, n, t, rd, rs, ax, ay) -> np.ndarray:
    """Eq. 1 one LED at a time in float64 Python, written from the paper, not the library."""
    n = np.asarray(n, float) / np.linalg.norm(n)
    t = np.asarray(t, float) - np.dot(t, n) * n
    t /= np.linalg.norm(t)
    b = np.cross(n, t)
    cam = rig.camera.position
    wo = (cam - p) / np.linalg.norm(cam - p)
    lo = np.array([wo @ t, wo @ b, wo @ n])
    out = np.zeros(rig.num_leds)
    for i, (xl, nl, e) in enumerate(zip(rig.positions, rig.normals, rig.power, strict=True)):
        d = xl - p
        r = math.sqrt(d @ d)
        wi = d / r
        li = np.array([wi @ t, wi @ b, wi @ n])
        cos_l = -(nl @ wi)
        if li[2] <= 0 or lo[2] <= 0 or cos_l <= 0:
            continue
        h = (li + lo) / np.linalg.norm(li + lo)
        dd = 1 / (math.pi * ax * ay * ((h[0] / ax) ** 2 + (h[1] / ay) ** 2 + h[2] ** 2) ** 2)

        def g1(w: np.ndarray) -> float:
            lam = (-1 + math.sqrt(1 + ((ax * w[0]) ** 2 + (ay * w[1]) ** 2) / w[2] ** 2)) / 2
            return 1 / (1 + lam)

        f = F0 + (1 - F0) * (1 - li @ h) ** 5
        brdf = rd / math.pi + rs * dd * f * g1(li) * g1(lo) / (4 * li[2] * lo[2])
        psi = rig.profile_values(np.full(rig.num_leds, cos_l))[i]
        out[i] = e * psi * brdf * li[2] * cos_l / r**2
    return out


def _render(rig, p, n, t, rd, rs, ax, ay, dtype=torch.float64, **kw) -> np.ndarray:
    rt = RigTensors.from_rig(rig, dtype=dtype)

    def col(v):
        return torch.tensor(np.atleast_2d(v), dtype=dtype)

    def vec(v):
        return torch.tensor(np.atleast_1d(v), dtype=dtype)

    return render_lumitexels(rt, col(p), col(n), col(t), vec(rd), vec(rs), vec(ax), vec(ay),
                             **kw).numpy()


CASES = [
    ([0, 0, 0], [0, 0, 1], [1, 0, 0], 0.5, 0.8, 0.05, 0.2),
    ([30, -40, 0], [0.3, -0.2, 0.93], [0.2, 1, 0], 0.1, 1.0, 0.006, 0.03),
    ([-55, 50, 0], [-0.5, 0.4, 0.77], [1, 1, 0.2], 0.9, 0.2, 0.5, 0.4),
]


@pytest.mark.parametrize("case", CASES)
def test_batched_renderer_matches_per_led_reference(mini_rig, case) -> None:
    p = np.array(case[0], float)
    expect = reference_lumitexel(mini_rig, p, *case[1:])
    got = _render(mini_rig, p, *case[1:])[0]
    assert np.allclose(got, expect, rtol=1e-9, atol=1e-12)
    assert got.max() > 0


def test_reference_with_angular_profile(mini_rig) -> None:
    doc = json.loads(resource_path("rigs", "mini.json").read_text())
    for board in doc["boards"]:
        board["profile"] = {"type": "cosine_power", "exponent": 1.5}
    rig = rig_from_dict(doc)
    case = CASES[1]
    got = _render(rig, np.array(case[0], float), *case[1:])[0]
    expect = reference_lumitexel(rig, np.array(case[0], float), *case[1:])
    assert np.allclose(got, expect, rtol=2e-4, atol=1e-10)  # table interpolation of Ψ
    assert np.all(got <= _render(mini_rig, np.array(case[0], float), *case[1:])[0] + 1e-12)


def test_full_rig_chunked_equals_unchunked(full_rig) -> None:
    gen = np.random.default_rng(4)
    k = 7
    p = np.c_[gen.uniform(-60, 60, (k, 2)), np.zeros(k)]
    n = np.c_[gen.normal(0, 0.3, (k, 2)), np.ones(k)]
    t = np.c_[np.ones(k), gen.normal(0, 1, (k, 2))]
    args = (p, n, t, gen.uniform(0, 1, k), gen.uniform(0, 1, k), gen.uniform(0.01, 0.5, k),
            gen.uniform(0.01, 0.5, k))
    whole = _render(full_rig, *args, dtype=torch.float32)
    chunked = _render(full_rig, *args, dtype=torch.float32, chunk_elements=20000)
    assert whole.shape == (k, 10240)
    assert np.allclose(whole, chunked, rtol=1e-6, atol=1e-7)
    expect = reference_lumitexel(full_rig, p[0], n[0], t[0], *[a[0] for a in args[3:]])
    assert np.allclose(whole[0], expect, rtol=2e-4, atol=1e-6)


def test_eq3_linearity_photograph_is_pattern_dot_lumitexel(mini_rig) -> None:
    """Dimming each LED by I_l (its power scaled) gives a photograph equal to I · m."""
    gen = np.random.default_rng(1)
    pattern = gen.uniform(0, 1, mini_rig.num_leds)
    case = CASES[0]
    m = _render(mini_rig, np.array(case[0], float), *case[1:])[0]
    doc = json.loads(resource_path("rigs", "mini.json").read_text())
    start = 0
    for board in doc["boards"]:
        count = board["columns"] * board["rows"]
        board["power"] = (np.asarray(board["power"]) * pattern[start:start + count]).tolist()
        start += count
    dimmed = _render(rig_from_dict(doc), np.array(case[0], float), *case[1:])[0]
    assert dimmed.sum() == pytest.approx(pattern @ m, rel=1e-12)


def _single_led_rig(led: list[float], normal: list[float]) -> object:
    doc = json.loads(resource_path("rigs", "mini.json").read_text())
    board = doc["boards"][0]
    col = [1.0, 0, 0] if abs(normal[0]) < 0.9 else [0, 1.0, 0]
    col = np.cross(normal, np.cross(col, normal))
    col /= np.linalg.norm(col)
    board.update(columns=1, rows=1, origin=led, normal=normal, column_axis=col.tolist(),
                 row_axis=np.cross(normal, col).tolist(), power=1000.0)
    doc["boards"] = [board]
    return rig_from_dict(doc)


def test_inverse_square_and_cosines() -> None:
    lam = ([0, 0, 1], [1, 0, 0], 1.0, 0.0, 0.1, 0.1)
    near = _render(_single_led_rig([0, 0, 100], [0, 0, -1]), [0, 0, 0], *lam)[0, 0]
    far = _render(_single_led_rig([0, 0, 200], [0, 0, -1]), [0, 0, 0], *lam)[0, 0]
    assert near / far == pytest.approx(4.0, rel=1e-6)
    assert near == pytest.approx(1000 / math.pi / 100**2, rel=1e-6)
    # tilting the surface normal by 40 deg (towards the camera side) scales by cos 40
    tilt = math.radians(40)
    tilted = _render(_single_led_rig([0, 0, 100], [0, 0, -1]), [0, 0, 0],
                     [0, -math.sin(tilt), math.cos(tilt)], [1, 0, 0], 1.0, 0.0, 0.1, 0.1)[0, 0]
    assert tilted / near == pytest.approx(math.cos(tilt), rel=1e-6)
    # tilting the LED by 30 deg scales by cos 30
    led_n = [0, math.sin(math.radians(30)), -math.cos(math.radians(30))]
    led_tilted = _render(_single_led_rig([0, 0, 100], led_n), [0, 0, 0], *lam)[0, 0]
    assert led_tilted / near == pytest.approx(math.cos(math.radians(30)), rel=1e-6)
    # an LED facing away gives nothing, and so does a point facing away from the camera
    assert _render(_single_led_rig([0, 0, 100], [0, 0, 1]), [0, 0, 0], *lam)[0, 0] == 0
    away = _render(_single_led_rig([0, 0, 100], [0, 0, -1]), [0, 0, 0],
                   [0, 0.8, 0.6], [1, 0, 0], 1.0, 1.0, 0.1, 0.1)[0, 0]
    assert away == 0  # n · ωo = 0.8 * (-0.707) + 0.6 * 0.707 < 0


@settings(max_examples=30, deadline=None)
@given(st.floats(-60, 60), st.floats(-60, 60), st.floats(0, 1.4), st.floats(0, 2 * math.pi),
       st.floats(0, 2 * math.pi), st.floats(0.006, 0.5), st.floats(0.006, 0.5),
       st.floats(0, 1), st.floats(0, 1))
@example(0.001953125, 0.0, 0.27297739959336176, 2.6933875144266692, 0.0, 0.5, 0.5, 0.0, 1.0)  # LED on horizon
def test_random_parameters_match_reference(mini_rig, x, y, th, ph, rot, ax, ay, rd, rs) -> None:
    n = np.array([math.sin(th) * math.cos(ph), math.sin(th) * math.sin(ph), math.cos(th)])
    helper = np.array([1.0, 0, 0]) if abs(n[0]) < 0.9 else np.array([0, 1.0, 0])
    u = np.cross(n, helper)
    u /= np.linalg.norm(u)
    t = math.cos(rot) * u + math.sin(rot) * np.cross(n, u)
    p = np.array([x, y, 0.0])
    got = _render(mini_rig, p, n, t, rd, rs, ax, ay)[0]
    expect = reference_lumitexel(mini_rig, p, n, t, rd, rs, ax, ay)
    assert np.all(np.isfinite(got)) and np.all(got >= 0)
    # the renderer guards G1's 1 / (n·ωi)² below n·ωi = 1e-6 (an LED on the point's horizon), where
    # both values are ~1e-6 of the peak and may differ 2x: hypothesis found n·ωi = 5.1e-7
    assert np.allclose(got, expect, rtol=1e-8, atol=1e-6 * expect.max() + 1e-12)


def test_renderer_gradients_flow(mini_rig) -> None:
    rt = RigTensors.from_rig(mini_rig, dtype=torch.float64)
    p = torch.tensor([[10.0, -5, 0]], dtype=torch.float64)
    n = torch.tensor([[0.1, -0.2, 1.0]], dtype=torch.float64, requires_grad=True)
    t = torch.tensor([[1.0, 0.2, 0.0]], dtype=torch.float64)
    ax = torch.tensor([0.1], dtype=torch.float64, requires_grad=True)
    m = render_lumitexels(rt, p, n, t, torch.tensor([0.3]).double(), torch.tensor([0.9]).double(),
                          ax, torch.tensor([0.2]).double())
    m.sum().backward()
    assert torch.isfinite(n.grad).all() and n.grad.abs().sum() > 0 and ax.grad.abs() > 0


def test_lumitexel_command(tmp_path: Path, capsys: pytest.CaptureFixture[str], mini_rig) -> None:
    points = [dict(position=CASES[i][0], normal=CASES[i][1], tangent=CASES[i][2],
                   rho_d=CASES[i][3], rho_s=CASES[i][4], alpha_x=CASES[i][5],
                   alpha_y=CASES[i][6]) for i in range(3)]
    src = tmp_path / "points.json"
    src.write_text(json.dumps(points))
    out = tmp_path / "m.npy"
    assert main(["lumitexel", "--rig", "mini", "--points", str(src), "--out", str(out)]) == 0
    m = np.load(out)
    assert m.dtype == np.float32 and m.shape == (3, 640)
    expect = reference_lumitexel(mini_rig, np.array(CASES[1][0], float), *CASES[1][1:])
    assert np.allclose(m[1], expect, rtol=1e-5, atol=1e-6)
    points[1].pop("alpha_x")
    src.write_text(json.dumps(points))
    assert main(["lumitexel", "--points", str(src), "--out", str(out)]) == 1
    assert "[1].alpha_x: is missing" in capsys.readouterr().err
