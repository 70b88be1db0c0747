"""OLAT fits of lumitexels rendered with a *true* rig, fitted with the nominal and with a calibrated rig.

``python -m pipeline.experiments.led_calibration_fit --calibrated CAL.json [--true-rig perturbed:0]``:
renders ``--points`` random SVBRDF points (the fitter's synthetic set) with the true rig's
LEDs, fits them (``pipeline.fit.fit_lumitexels``) once believing the nominal rig and once the
calibrated rig file, and prints the fitter's median errors for both (docs/calibration.md).
Slow-ish (two fits); never part of the tests.
"""

from __future__ import annotations

import argparse
import json

import numpy as np


def main(argv: list[str] | None = None) -> int:
    from pipeline.calibration.led_geometry import true_rig_from_spec
    from pipeline.fit.fitter import fit_lumitexels
    from pipeline.fit.metrics import parameter_errors, summary
    from pipeline.fit.synthetic import synthetic_set
    from pipeline.physics.rig import load_rig

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--rig", default="mini")
    p.add_argument("--calibrated", required=True, help="rig file from lumistage calibrate led-geometry")
    p.add_argument("--true-rig", default="perturbed:0", help="perturbed:SEED or a rig file")
    p.add_argument("--points", type=int, default=400)
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args(argv)
    nominal = load_rig(args.rig)
    true_rig = true_rig_from_spec(args.true_rig, nominal)
    data = synthetic_set(true_rig, args.points, seed=args.seed)
    vis = data.visible
    out = {}
    for label, rig in (("true", true_rig), ("nominal", nominal), ("calibrated", load_rig(args.calibrated))):
        fit = fit_lumitexels(rig, data.lumitexels[vis], data.positions[vis])
        fitted = {"normal": fit.normal, "tangent": fit.tangent, "alpha_x": fit.alpha_x,
                  "alpha_y": fit.alpha_y, "rho_d": fit.rho_d, "rho_s": fit.rho_s}
        truth = {k: np.asarray(v)[vis] for k, v in data.truth.items()}
        s = summary(parameter_errors(truth, fitted), truth["rho_s"], np.ones(int(vis.sum()), bool))
        s["median_residual"] = float(np.median(fit.residual))
        out[label] = s
        print(f"{label:>10}: normal {s['median_normal_deg']:.3f} deg, "
              f"alpha {100 * s['median_alpha_rel']:.2f} %, "
              f"rho_d {s['median_rho_d_abs']:.4f}, rho_s {s['median_rho_s_abs']:.4f}, "
              f"residual {100 * s['median_residual']:.3f} %", flush=True)
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
