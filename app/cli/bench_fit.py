"""``lumistage bench fit``: the batched fitter against scipy.optimize.least_squares per point."""

from __future__ import annotations

import argparse
from typing import Any


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("fit", help="batched LM fitter vs scipy least_squares: points/s and errors",
                       description="Fit the same synthetic lumitexels (Sec. 5.2 parameters, "
                       "rendered; points whose lumitexel is all zero are left out) with the "
                       "batched fitter and with scipy.optimize.least_squares one point at a "
                       "time (same model, bounds and start), and print speed and errors.")
    p.add_argument("--rig", default="kang2018-gt", help="built-in rig name or rig file")
    p.add_argument("--points", type=int, default=1000, help="points for the batched fitter")
    p.add_argument("--scipy-points", type=int, default=None,
                   help="the first K of those also fitted by scipy (default: min(points, 60); 0: skip scipy)")
    p.add_argument("--noise", type=float, default=0.0, help="multiplicative noise sigma, e.g. 0.01")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=None, help="torch CPU threads (default: torch's)")
    p.add_argument("--rounds", type=int, default=3,
                   help="interleave the two fitters in this many rounds (fair under varying load); "
                   "the batched fitter fits all points every round")
    p.add_argument("--dtype", choices=("float32", "float64"), default="float32",
                   help="precision of the batched fitter (default float32)")
    p.add_argument("--device-torch", dest="torch_device", default="cpu", help="cpu, cuda, auto")
    p.add_argument("--json", action="store_true", help="print JSON")
    p.set_defaults(func=run)


def _scipy_fit(rig: Any, lumitexels: Any, positions: Any) -> tuple[dict[str, Any], float, Any]:
    import time

    import numpy as np
    import torch

    from pipeline.fit.fitter import first_start
    from pipeline.fit.lm import LmSettings
    from pipeline.fit.model import point_geometry
    from pipeline.fit.reference import PointProblem, as_fit, fit_point, start_vector
    from pipeline.lumitexel import RigTensors

    settings = LmSettings()
    rt = RigTensors.from_rig(rig, "cpu", torch.float32)
    y = torch.as_tensor(lumitexels)
    with torch.no_grad():
        geo = point_geometry(rt, torch.as_tensor(positions))
        s0 = first_start(rig, geo, y, settings)  # the batched fitter's start (not timed)
    geo64 = [a.double().numpy() for a in (geo.wi, geo.h, geo.wo, geo.led_factor, geo.fresnel)]
    y64 = y.double().numpy()
    frames = s0.frame.double().numpy()
    out, residual = [], []
    t0 = time.perf_counter()
    for i in range(y.shape[0]):
        prob = PointProblem(geo64[0][i].T, geo64[1][i].T, geo64[2][i], geo64[3][i], geo64[4][i], y64[i])
        x0 = start_vector(frames[i, 2], frames[i, 0], float(s0.log_ax[i].exp()),
                          float(s0.log_ay[i].exp()), float(s0.rho_d[i]), float(s0.rho_s[i]))
        x = fit_point(prob, x0, settings.alpha_min, settings.alpha_max, settings.normal_z_min)
        out.append(as_fit(x))
        residual.append(np.linalg.norm(prob.residual(x)) / max(np.linalg.norm(y64[i]), 1e-30))
    dt = time.perf_counter() - t0
    # stored as float32, like FitResult, so both sides are compared at the same output precision
    fit = {k: np.array([o[k] for o in out]).astype(np.float32) for k in out[0]}
    return fit, dt, np.array(residual)


def _errors(truth: dict[str, Any], fit: dict[str, Any], residual: Any) -> dict[str, float]:
    import numpy as np

    from pipeline.fit.metrics import parameter_errors, summary

    e = parameter_errors(truth, fit)
    s = summary(e, truth["rho_s"], np.ones(len(residual), dtype=bool))
    s["median_residual"] = float(np.median(residual))
    return s


def run(args: argparse.Namespace) -> int:
    import time

    import numpy as np
    import torch

    from app.cli.common import print_json, torch_device
    from pipeline.errors import LumistageError
    from pipeline.fit import fit_lumitexels
    from pipeline.fit.synthetic import synthetic_set
    from pipeline.rig import load_rig

    if args.points < 1:
        raise LumistageError("--points must be at least 1")
    if args.threads:
        torch.set_num_threads(args.threads)
    device = torch_device(args.torch_device)
    rig = load_rig(args.rig)
    # draw extra, keep the points that receive any light at all
    data = synthetic_set(rig, int(args.points * 1.5) + 16, seed=args.seed, noise=args.noise)
    keep = np.nonzero(data.visible)[0][: args.points]
    truth = {k: v[keep] for k, v in data.truth.items()}
    lum, pos = data.lumitexels[keep], data.positions[keep]
    n = len(keep)
    k = min(n, args.scipy_points if args.scipy_points is not None else 60)

    dtype = getattr(torch, args.dtype)
    fit_lumitexels(rig, lum[:16], pos[:16], device=device, dtype=dtype)  # warm up
    # Interleave the two fitters in rounds so that a change of machine load (this is a
    # shared machine) affects both timings alike. Every round the batched fitter fits all
    # points (its batch size matters, as it does in reconstruction), scipy its share.
    rounds = max(1, min(args.rounds, k)) if k > 0 else 1
    s_cuts = np.linspace(0, k, rounds + 1).astype(int)
    t_batched, t_scipy = 0.0, 0.0
    result = None
    scipy_parts: list[tuple[dict[str, Any], Any]] = []
    for r in range(rounds):
        if device.startswith("cuda"):
            torch.cuda.synchronize()
        t0 = time.perf_counter()
        result = fit_lumitexels(rig, lum, pos, device=device, dtype=dtype)
        if device.startswith("cuda"):
            torch.cuda.synchronize()
        t_batched += time.perf_counter() - t0
        sl = slice(s_cuts[r], s_cuts[r + 1])
        if k > 0 and sl.stop > sl.start:
            fit_s, dt_s, res_s = _scipy_fit(rig, lum[sl], pos[sl])
            t_scipy += dt_s
            scipy_parts.append((fit_s, res_s))
    assert result is not None
    batched_all = _errors(truth, result.arrays(), result.residual)
    bps = n * rounds / t_batched
    report: dict[str, Any] = {
        "rig": rig.name, "num_leds": rig.num_leds, "device": device, "dtype": args.dtype,
        "threads": torch.get_num_threads(), "noise": args.noise, "seed": args.seed,
        "points": n, "scipy_points": k, "rounds": rounds, "batched_points_per_s": bps,
        "batched_seconds_per_1m_points_extrapolated": 1e6 / bps, "batched": batched_all,
    }
    rows = [("batched (all points)", batched_all)]
    if k > 0:
        sub = {kk: v[:k] for kk, v in truth.items()}
        batched_sub = _errors(sub, result.take(slice(0, k)).arrays(), result.residual[:k])
        scipy_fit = {name: np.concatenate([f[name] for f, _ in scipy_parts]) for name in scipy_parts[0][0]}
        scipy_res = np.concatenate([res for _, res in scipy_parts])
        scipy_errs = _errors(sub, scipy_fit, scipy_res)
        sps = k / t_scipy
        report.update({"scipy_points_per_s": sps, "speedup": bps / sps,
                       "batched_on_scipy_points": batched_sub, "scipy": scipy_errs})
        rows = [("batched (same points)", batched_sub), ("scipy", scipy_errs)]
    if args.json:
        print_json(report)
        return 0
    print(f"{rig.name} ({rig.num_leds} LEDs), {device}, {args.dtype}, {report['threads']} threads, "
          f"noise {args.noise}")
    print(f"  batched: {bps:9.1f} points/s over {n} points  (1M points: ~{1e6 / bps / 60:.1f} min)")
    if k > 0:
        print(f"  scipy  : {report['scipy_points_per_s']:9.2f} points/s over {k} points   "
              f"speedup {report['speedup']:.0f}x")
    for name, errs in rows:
        print(f"  {name:<22} median normal {errs['median_normal_deg']:.4f} deg, alpha rel "
              f"{errs['median_alpha_rel']:.4f}, rho_d abs {errs['median_rho_d_abs']:.5f}, "
              f"residual {errs['median_residual']:.5f}")
    return 0
