"""The fused CPU kernels compute exactly what the torch model computes, and fits agree."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch

from pipeline.fit import fit_lumitexels, kernels
from pipeline.fit.engines import CompiledCpuEngine, select_engine
from pipeline.fit.lm import LmSettings, LmState, initial_state, levenberg_marquardt
from pipeline.fit.model import evaluate, point_geometry
from pipeline.fit.nnls import gram
from pipeline.fit.problem import project
from pipeline.fit.refine import refine_with_measurements
from pipeline.fit.start import frame_from, ranked_starts
from pipeline.fit.synthetic import synthetic_set
from pipeline.physics.lumitexel import RigTensors
from pipeline.physics.rig import rig_from_dict
from pipeline.physics.synthesis import sample_parameters
from pipeline.resources import resource_path

pytestmark = pytest.mark.skipif(not kernels.available(), reason="numba kernels not available")


def trial_costs(geo, y, frame, alpha_x, alpha_y, projection=None):  # type: ignore[no-untyped-def]
    """The trial costs of the engine a fit on ``y``'s device would choose."""
    return select_engine(y.device).trial_costs(geo, y, frame, alpha_x, alpha_y, projection)


def uses_kernels(device: torch.device) -> bool:
    return isinstance(select_engine(device), CompiledCpuEngine)


def _problem(rig, n: int, dtype: torch.dtype, seed: int = 0):
    """Random points at perturbed parameters, incl. normals facing away from the camera."""
    gen = torch.Generator().manual_seed(seed)
    p = sample_parameters(n, rig.sample_region, gen, dtype=dtype)
    rt = RigTensors.from_rig(rig, dtype=dtype)
    weight = (torch.rand(n, rig.num_leds, generator=gen) > 0.1).to(dtype)  # dropped entries
    geo = point_geometry(rt, p.position, weight)
    normal = p.normal.clone()
    normal[: n // 8, :2] *= 40.0  # grazing and back-facing normals: masks must agree
    frame = frame_from(normal, p.tangent)
    y = torch.rand(n, rig.num_leds, generator=gen, dtype=dtype) * weight * 0.01
    return geo, frame, p, y


def _reference(terms, p, target: torch.Tensor) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The torch model's Gram entries (N, 6), JᵀJ (N, 7, 7) and Jᵀr (N, 7), float64."""
    a, b, c, pp, q = gram(terms.md.double(), terms.ms.double(), target.double())
    grams = torch.stack([a, b, c, pp, q, (target.double() ** 2).sum(-1)], dim=-1).numpy()
    if terms.jac is None:
        return grams, np.empty(0), np.empty(0)
    jac = terms.jac.double()
    r = (p.rho_d[:, None] * terms.md + p.rho_s[:, None] * terms.ms - target).double()
    return (grams, torch.bmm(jac, jac.transpose(1, 2)).numpy(),
            torch.bmm(jac, r.unsqueeze(-1)).squeeze(-1).numpy())


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_trial_gram_matches_torch_model(gt_rig, dtype: torch.dtype) -> None:
    geo, frame, p, y = _problem(gt_rig, 40, dtype)
    ref = _reference(evaluate(geo, frame, p.alpha_x, p.alpha_y), p, y)[0]
    out = np.empty((40, 6))
    arrays = geo.kernel_arrays()
    kernels.trial_gram_kernel(np.arange(40), *arrays, frame.double().numpy(), p.alpha_x.double().numpy(),
                              p.alpha_y.double().numpy(), y.numpy(), np.zeros((0, 0)), out)
    tol = 1e-5 if dtype == torch.float32 else 1e-10
    scale = np.abs(ref).max(axis=0)
    assert np.all(np.abs(out - ref) <= tol * scale), np.abs(out - ref).max(axis=0) / scale


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_normal_equations_match_torch_jacobian(gt_rig, dtype: torch.dtype) -> None:
    geo, frame, p, y = _problem(gt_rig, 40, dtype, seed=1)
    _, ref_jtj, ref_g = _reference(evaluate(geo, frame, p.alpha_x, p.alpha_y, p.rho_d, p.rho_s), p, y)
    arrays = geo.kernel_arrays()
    params = [t.double().numpy() for t in (frame, p.alpha_x, p.alpha_y, p.rho_d, p.rho_s)]
    tol = 2e-5 if dtype == torch.float32 else 1e-10
    jtj, g = np.empty((7, 7)), np.empty(7)
    for i in range(3, 40, 2):
        kernels.point_normal_equations(i, *arrays, y.numpy(), *(a[i] for a in params), jtj, g)
        scale = np.abs(ref_jtj[i]).max() + 1e-300
        assert np.abs(jtj - ref_jtj[i]).max() <= tol * scale, i
        gs = np.abs(ref_g[i]).max() + 1e-300
        assert np.abs(g - ref_g[i]).max() <= tol * max(gs, np.sqrt(scale) * 1e-3), i


def test_trial_costs_match_the_torch_path(gt_rig, monkeypatch: pytest.MonkeyPatch) -> None:
    geo, frame, p, y = _problem(gt_rig, 64, torch.float64, seed=2)
    assert uses_kernels(y.device)
    fused = trial_costs(geo, y, frame, p.alpha_x, p.alpha_y)
    monkeypatch.setenv("LUMISTAGE_FIT_KERNELS", "0")
    assert not uses_kernels(y.device)
    ref = trial_costs(geo, y, frame, p.alpha_x, p.alpha_y)
    for ours, theirs in zip(fused, ref, strict=True):
        assert torch.allclose(ours, theirs, rtol=1e-9, atol=1e-12 * float(theirs.abs().max()))


def test_threads_split_points_without_changing_results(gt_rig) -> None:
    geo, frame, p, y = _problem(gt_rig, 64, torch.float32, seed=3)
    before = torch.get_num_threads()
    try:
        torch.set_num_threads(1)
        one = trial_costs(geo, y, frame, p.alpha_x, p.alpha_y)
        torch.set_num_threads(2)
        two = trial_costs(geo, y, frame, p.alpha_x, p.alpha_y)
    finally:
        torch.set_num_threads(before)
    for a, b in zip(one, two, strict=True):
        assert torch.equal(a, b)


def test_fused_and_torch_fits_agree(gt_rig, monkeypatch: pytest.MonkeyPatch) -> None:
    data = synthetic_set(gt_rig, 120, seed=5, noise=0.01)
    keep = np.nonzero(data.visible)[0][:80]
    lum, pos = data.lumitexels[keep], data.positions[keep]
    fused = fit_lumitexels(gt_rig, lum, pos)
    monkeypatch.setenv("LUMISTAGE_FIT_KERNELS", "0")
    plain = fit_lumitexels(gt_rig, lum, pos)
    # the same optimum: the two differ only in float32 rounding of the reductions
    cos = np.clip(np.sum(fused.normal * plain.normal, axis=1), -1, 1)
    angle = np.degrees(np.arccos(cos))
    assert np.median(angle) < 0.01 and np.mean(angle < 0.1) >= 0.95
    assert np.median(np.abs(fused.residual - plain.residual) / plain.residual) < 1e-3
    assert np.all(np.isfinite(fused.residual))


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
@pytest.mark.parametrize("profiled", [False, True])
def test_point_geometry_kernel_matches_torch(mini_rig, profiled: bool, dtype: torch.dtype,
                                             monkeypatch: pytest.MonkeyPatch) -> None:
    """The kernel computes in the geometry's dtype: float64 to the last bits, float32 to its
    rounding (a reconstruction's)."""
    rig = mini_rig
    if profiled:
        doc = json.loads(resource_path("rigs", "mini.json").read_text())
        for board in doc["boards"]:
            board["profile"] = {"type": "cosine_power", "exponent": 1.5}
        rig = rig_from_dict(doc)
    rt = RigTensors.from_rig(rig, dtype=dtype)
    assert (rt.profile_table is not None) == profiled
    gen = torch.Generator().manual_seed(7)
    pos = ((torch.rand(30, 3, generator=gen, dtype=torch.float64) - 0.5) * 60).to(dtype)
    pos[:, 2] = 0
    weight = (torch.rand(30, rig.num_leds, generator=gen) > 0.2).to(dtype)
    fused = point_geometry(rt, pos, weight)
    monkeypatch.setenv("LUMISTAGE_FIT_KERNELS", "0")
    plain = point_geometry(rt, pos, weight)
    rtol, atol = (1e-12, 1e-14) if dtype == torch.float64 else (2e-5, 1e-6)
    for name in ("wi", "h", "wo", "led_factor", "fresnel", "spec_factor"):
        a, b = getattr(fused, name), getattr(plain, name)
        assert a.dtype == dtype, name
        assert torch.allclose(a, b, rtol=rtol, atol=atol * float(b.abs().max())), name


@pytest.mark.parametrize("case", ["free", "on_bounds", "isotropic"])
def test_compiled_lm_takes_the_torch_loops_steps(mini_rig, case: str,
                                                 monkeypatch: pytest.MonkeyPatch) -> None:
    """Same starts, float64: the per-point compiled loop and the batched torch loop agree
    (``on_bounds``: roughness starts on the box, so steps that push out are held;
    ``isotropic``: ln αy tied to ln αx and no turn about the normal, LmSettings.isotropic)."""
    data = synthetic_set(mini_rig, 90, seed=8, noise=0.01)
    keep = np.nonzero(data.visible)[0][:60]
    y = torch.as_tensor(data.lumitexels[keep], dtype=torch.float64)
    pos = torch.as_tensor(data.positions[keep], dtype=torch.float64)
    geo = point_geometry(RigTensors.from_rig(mini_rig, dtype=torch.float64), pos)
    settings = LmSettings(isotropic=case == "isotropic")
    start = ranked_starts(geo, y, settings)[0]
    if case == "on_bounds":
        start.log_ax[::2] = math.log(settings.alpha_min)
        start.log_ay[1::2] = math.log(settings.alpha_max)
        start = initial_state(geo, y, start.frame, start.log_ax.exp(), start.log_ay.exp())
    if case == "isotropic":
        alpha = torch.exp(0.5 * (start.log_ax + start.log_ay))
        alpha[::3] = settings.alpha_max  # some on the box's bound as well
        start = initial_state(geo, y, start.frame, alpha, alpha.clone())
    fields = LmState.__dataclass_fields__

    def copy(s: LmState) -> LmState:
        return LmState(*(getattr(s, f).clone() for f in fields))

    compiled = levenberg_marquardt(geo, y, copy(start), settings)
    monkeypatch.setenv("LUMISTAGE_FIT_KERNELS", "0")
    batched = levenberg_marquardt(geo, y, copy(start), settings)
    assert compiled.converged.float().mean() >= 0.9
    assert torch.equal(compiled.converged, batched.converged)
    same_path = compiled.iterations == batched.iterations
    assert same_path.float().mean() >= 0.9, (compiled.iterations, batched.iterations)
    rel = (compiled.cost - batched.cost).abs() / batched.cost
    assert float(rel[same_path].max()) < 1e-6
    n_c, n_b = compiled.frame[:, 2], batched.frame[:, 2]
    angle = torch.rad2deg(torch.arccos(torch.clamp((n_c * n_b).sum(-1), max=1.0)))
    assert float(angle[same_path].max()) < 1e-3
    assert torch.allclose(compiled.log_ax[same_path], batched.log_ax[same_path], atol=1e-5)
    if case == "isotropic":
        for fitted in (compiled, batched):
            assert torch.equal(fitted.log_ax, fitted.log_ay)
            assert bool((fitted.cost < start.cost).any())


@pytest.mark.parametrize("kernels_on", ["1", "0"])
def test_rows_fit_the_subset_as_its_own_copy_would(mini_rig, kernels_on: str,
                                                   monkeypatch: pytest.MonkeyPatch) -> None:
    """``rows``: trial costs and LM of some points of a geometry (repeats allowed, as the
    fitter's retries use them) equal those of the selected copy, on both engines."""
    monkeypatch.setenv("LUMISTAGE_FIT_KERNELS", kernels_on)
    data = synthetic_set(mini_rig, 60, seed=3, noise=0.01)
    keep = np.nonzero(data.visible)[0][:40]
    y = torch.as_tensor(data.lumitexels[keep], dtype=torch.float32)
    geo = point_geometry(RigTensors.from_rig(mini_rig, dtype=torch.float32),
                         torch.as_tensor(data.positions[keep], dtype=torch.float32))
    rows = torch.tensor([5, 0, 17, 5, 39, 22])
    settings = LmSettings()
    start = ranked_starts(geo.select(rows), y[rows], settings)[0]
    fields = LmState.__dataclass_fields__

    def copy(s: LmState) -> LmState:
        return LmState(*(getattr(s, f).clone() for f in fields))

    # equal but for the last float32 bits: the kernels' vector loops round by where the arrays
    # lie in memory (docs/distributed.md), and the copy lies elsewhere
    ax, ay = start.log_ax.exp(), start.log_ay.exp()
    by_rows = initial_state(geo, y, start.frame, ax, ay, rows=rows)
    by_copy = initial_state(geo.select(rows), y[rows], start.frame, ax, ay)
    for f in ("rho_d", "rho_s", "cost"):
        assert torch.allclose(getattr(by_rows, f), getattr(by_copy, f), rtol=1e-5, atol=0), f
    fitted_rows = levenberg_marquardt(geo, y, copy(start), settings, rows=rows)
    fitted_copy = levenberg_marquardt(geo.select(rows), y[rows], copy(start), settings)
    assert int(fitted_rows.iterations.sum()) > 0
    assert torch.allclose(fitted_rows.cost, fitted_copy.cost, rtol=1e-4, atol=0)
    assert torch.allclose(fitted_rows.frame, fitted_copy.frame, atol=1e-3)


def test_warm_up_compiles_every_kernel_for_float32() -> None:
    from pipeline.fit import lm_kernel
    from pipeline.fit.warmup import warm_up

    assert warm_up() > 0
    for kernel in (kernels.point_geometry_kernel, kernels.trial_gram_kernel, lm_kernel.lm_points):
        assert any("float32" in str(sig) for sig in kernel.signatures), kernel


@pytest.mark.parametrize("dtype,w_dtype", [(torch.float32, torch.float64), (torch.float64, torch.float64),
                                            (torch.float32, torch.float32), (torch.float64, torch.float32)])
def test_projected_kernels_match_torch(mini_rig, dtype: torch.dtype, w_dtype: torch.dtype) -> None:
    """Measurements W m (the refinement's residual): the kernels sum into W's rows, in float64
    or block by block in float32 (the engines' Wᵀ, projection_for_kernels) into float64 totals."""
    from pipeline.fit.engines.compiled import projection_for_kernels

    geo, frame, p, _ = _problem(mini_rig, 30, dtype, seed=9)
    gen = torch.Generator().manual_seed(10)
    # W as float32 holds it (the kernels' float32 Wᵀ loses nothing of it), compared in `dtype`
    w = torch.rand(16, mini_rig.num_leds, generator=gen).to(dtype)
    b = torch.rand(30, 16, generator=gen, dtype=dtype)
    terms = project(evaluate(geo, frame, p.alpha_x, p.alpha_y, p.rho_d, p.rho_s), w)
    ref, ref_jtj, ref_g = _reference(terms, p, b)
    arrays = geo.kernel_arrays()
    params = [t.double().numpy() for t in (frame, p.alpha_x, p.alpha_y, p.rho_d, p.rho_s)]
    pt = w.t().to(w_dtype).contiguous().numpy()
    if w_dtype == torch.float32:
        assert np.array_equal(pt, projection_for_kernels(w))
    # with float32 Wᵀ the blocks are computed in float32 (sharp lobes turn h's rounding into
    # ~1e-5 of Ms), the accuracy of float32 geometry, the reconstruction's
    tol = 3e-5 if torch.float32 in (dtype, w_dtype) else 1e-10
    out, jtj, g = np.empty(6), np.empty((7, 7)), np.empty(7)
    for i in range(30):
        kernels.point_gram_projected(i, *arrays, b.numpy(), pt, *(a_[i] for a_ in params[:3]), out)
        assert np.all(np.abs(out - ref[i]) <= tol * np.abs(ref).max(axis=0)), i
        kernels.point_normal_equations_projected(i, *arrays, b.numpy(), pt, *(a_[i] for a_ in params), jtj, g)
        scale = np.abs(ref_jtj[i]).max() + 1e-300
        assert np.abs(jtj - ref_jtj[i]).max() <= tol * scale, i
        assert np.abs(g - ref_g[i]).max() <= tol * max(np.abs(ref_g[i]).max(), np.sqrt(scale) * 1e-3), i


def test_refinement_agrees_with_and_without_kernels(mini_rig, monkeypatch: pytest.MonkeyPatch) -> None:
    data = synthetic_set(mini_rig, 90, seed=12)
    keep = np.nonzero(data.visible)[0][:50]
    lum, pos = data.lumitexels[keep], data.positions[keep]
    gen = torch.Generator().manual_seed(13)
    w = torch.rand(16, mini_rig.num_leds, generator=gen)
    meas = torch.as_tensor(lum) @ w.t()
    noisy = meas * (1 + 0.01 * torch.randn(meas.shape, generator=gen))
    rgb = noisy.unsqueeze(1).expand(-1, 3, -1).numpy()
    start = fit_lumitexels(mini_rig, lum * (1 + 0.05 * np.sin(np.arange(lum.shape[1]))), pos)
    fused = refine_with_measurements(mini_rig, start, rgb, w, pos)
    monkeypatch.setenv("LUMISTAGE_FIT_KERNELS", "0")
    plain = refine_with_measurements(mini_rig, start, rgb, w, pos)
    assert np.all(np.isfinite(fused.residual))
    # both stop at the noise level from the same starts: residuals agree, and beat the start's
    assert np.median(fused.residual) <= 1.1 * np.median(plain.residual)
    assert np.median(fused.residual) <= 0.012  # the measurements' 1 % noise
    assert np.mean(fused.iterations - start.iterations) > 1  # it did refine
    cos = np.clip(np.sum(fused.normal * plain.normal, axis=1), -1, 1)
    assert np.median(np.degrees(np.arccos(cos))) < 0.5


@pytest.mark.parametrize("projected", [False, True])
def test_compiled_colour_pass_matches_torch(mini_rig, projected: bool) -> None:
    """colour_kernel.colour_points (float64 Gram entries) against the torch model's colour NNLS,
    residual, ‖Ms‖ and lobe test, for lumitexels and for measurements W m, incl. back-facing normals."""
    from pipeline.fit.engines import BatchedTorchEngine

    geo, frame, p, _ = _problem(mini_rig, 40, torch.float32, seed=11)
    gen = torch.Generator().manual_seed(12)
    w = torch.rand(16, mini_rig.num_leds, generator=gen) if projected else None
    terms = project(evaluate(geo, frame, p.alpha_x, p.alpha_y), w)
    # targets near a real fit (so the albedos are interior) plus noise, three channels
    base = p.rho_d[:, None] * terms.md + p.rho_s[:, None] * terms.ms
    rgb = torch.stack([base * s for s in (0.7, 1.0, 1.3)], dim=1)
    rgb = rgb + 0.02 * rgb.abs().amax(dim=-1, keepdim=True) * torch.rand(rgb.shape, generator=gen)
    got = CompiledCpuEngine().colour_fit(geo, rgb, frame, p.alpha_x, p.alpha_y, w)
    # the reference in float64 of the same float32 inputs (the kernel sums in float64)
    import dataclasses

    geo64 = type(geo)(*(getattr(geo, f.name).double() for f in dataclasses.fields(geo)))
    ref = BatchedTorchEngine().colour_fit(geo64, rgb.double(), frame.double(), p.alpha_x.double(),
                                          p.alpha_y.double(), None if w is None else w.double())
    for name in ("rho_d", "rho_s", "residual", "spec_norm"):
        a, b = getattr(got, name).double(), getattr(ref, name)
        assert a.shape == b.shape, name
        assert torch.allclose(a, b, rtol=1e-5, atol=1e-6 * float(b.abs().max()) + 1e-12), name
    if projected:
        assert got.lobe_s_min is None and ref.lobe_s_min is None
    else:
        assert got.lobe_s_min is not None and ref.lobe_s_min is not None
        finite = torch.isfinite(ref.lobe_s_min)
        assert torch.equal(torch.isfinite(got.lobe_s_min), finite)
        assert torch.allclose(got.lobe_s_min[finite].double(), ref.lobe_s_min[finite], rtol=1e-5)


def test_the_kernel_cache_is_keyed_by_every_kernel_module(tmp_path) -> None:
    """A change in any kernel module (not only a kernel's own file, all numba checks) gives
    the compiled kernels a fresh cache folder; without their sources there is none."""
    import shutil
    from pathlib import Path

    import numba

    folder = Path(kernels.__file__).parent
    for name in kernels.KERNEL_MODULES:
        shutil.copy(folder / name, tmp_path / name)
    before = kernels.kernel_sources_hash(tmp_path)
    assert before == kernels.kernel_sources_hash(folder)
    helper = tmp_path / "kernels.py"  # the helpers lm_kernel's cached LM is compiled with
    helper.write_text(helper.read_text() + "\n# changed\n")
    assert kernels.kernel_sources_hash(tmp_path) not in (None, before)
    (tmp_path / "lm_kernel.py").unlink()
    assert kernels.kernel_sources_hash(tmp_path) is None
    assert str(kernels.kernel_cache_dir(Path(numba.config.CACHE_DIR).parent)) == numba.config.CACHE_DIR
    assert Path(numba.config.CACHE_DIR).name == f"numba-kernels-{before}"


@pytest.mark.parametrize("saturation", [None, 0.5])
def test_screening_kernels_match_the_torch_expressions(gt_rig, saturation: float | None,
                                                       monkeypatch: pytest.MonkeyPatch) -> None:
    """The compiled screen: the grey mean is torch's to the bit where every entry counts; a
    chunk with a NaN, an infinity or a clipped entry goes to the exact torch path (None); the
    lit-LED count and diffuse reference are the torch ones."""
    from pipeline.fit import screen
    from pipeline.fit.fitter import _entry_weights

    gen = torch.Generator().manual_seed(3)
    rgb = torch.rand(12, 3, gt_rig.num_leds, generator=gen) * 0.4
    grey = screen.clean_grey(rgb, saturation)
    assert grey is not None and torch.equal(grey, rgb.mean(dim=1))
    weight = _entry_weights(rgb, saturation)[0]
    assert bool((weight == 1).all())
    for spoil in (math.nan, math.inf, 0.9):  # 0.9: at or above the saturation
        bad = rgb.clone()
        bad[5, 1, 17] = spoil
        if spoil == 0.9 and saturation is None:  # no saturation given: a plateau at the top clips
            bad[5, :, 17:20] = 0.9
        assert screen.clean_grey(bad, saturation) is None, spoil
        assert not bool((_entry_weights(bad, saturation)[0] == 1).all()), spoil
    geo = point_geometry(RigTensors.from_rig(gt_rig), (torch.rand(12, 3, generator=gen) - 0.5) * 80)
    geo.led_factor[3, 40:] = 0.0  # a point that few LEDs light
    ref, lit = screen.lit_reference(geo)
    monkeypatch.setenv("LUMISTAGE_FIT_KERNELS", "0")
    ref_t, lit_t = screen.lit_reference(geo)
    assert torch.equal(lit, lit_t) and float(lit[3]) <= 40
    assert torch.allclose(ref, ref_t, rtol=1e-5)
