"""``lumistage bench fit``: the batched fitter against scipy.optimize.least_squares per point."""

from __future__ import annotations

import argparse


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


def run(args: argparse.Namespace) -> int:
    import torch

    from app.cli.common import print_json, torch_device
    from pipeline.bench.fit import compare_fitters

    if args.threads:
        torch.set_num_threads(args.threads)
    report = compare_fitters(args.rig, args.points, args.scipy_points, args.noise, args.seed, args.rounds,
                             args.dtype, torch_device(args.torch_device))
    rows = report.pop("rows")
    rig_name, num_leds, n, k = report["rig"], report["num_leds"], report["points"], report["scipy_points"]
    bps, device = report["batched_points_per_s"], report["device"]
    if args.json:
        print_json(report)
        return 0
    print(f"{rig_name} ({num_leds} LEDs), {device}, {args.dtype}, {report['threads']} threads, "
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
