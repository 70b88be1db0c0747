"""``lumistage calibrate led-geometry``: LED positions, normals, power and Ψ into a version-2 rig file."""

from __future__ import annotations

import argparse


def register(sub: argparse._SubParsersAction) -> None:
    s = sub.add_parser("led-geometry", help="LED positions (flat mirror), normals, power and Ψ (diffuse "
                       "patch) into a calibrated rig file",
                       description="Photographs every chosen LED alone in a flat mirror at known poses "
                       "(positions by triangulation), then on the diffuse patch (normal, RGB power, Ψ); "
                       "writes a version-2 rig file. A model is trained for one rig hash: retrain for the "
                       "calibrated rig. See docs/calibration.md.")
    s.add_argument("--rig", default="mini", help="the nominal rig, name or file")
    s.add_argument("--out", required=True, help="calibrated rig file to write (JSON)")
    s.add_argument("--virtual", action="store_true", help="photograph with the virtual rig (required: a "
                   "real mirror stage is not wired in yet)")
    s.add_argument("--true-rig", default="perturbed:0",
                   help="virtual: the rig the virtual devices really have: perturbed:SEED (the nominal "
                   "rig, LEDs moved 1-2 mm, tilted 1.5-2.5°, Ψ = cos^k, k in [0.3, 2], power ±5 %%) or a "
                   "rig file")
    s.add_argument("--every", type=int, default=1, help="calibrate every N-th LED (default all)")
    s.add_argument("--board", help="calibrate only this board's LEDs")
    s.add_argument("--scale", type=int, default=2, help="virtual: mirror photographs at this x the rig "
                   "camera's resolution")
    s.add_argument("--binning", type=int, default=1, help="virtual: patch photographs binned")
    s.add_argument("--frames", type=int, default=4, help="patch photographs averaged per LED")
    s.add_argument("--no-mirror-photometry", action="store_true",
                   help="fit normal and Ψ from the patch alone, not also from the mirror images' brightness")
    s.add_argument("--albedo", type=float, default=0.8, help="the diffuse patch's albedo")
    s.add_argument("--seed", type=int, default=0, help="virtual: sensor noise seed")
    s.add_argument("--report", help="also write the figures as JSON here")
    s.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    import json
    from pathlib import Path

    from pipeline.calibration.led_geometry import true_rig_from_spec
    from pipeline.calibration.led_virtual import figures, run_virtual, select_leds
    from pipeline.errors import LumistageError
    from pipeline.physics.rig import load_rig, save_rig_dict

    if not args.virtual:
        raise LumistageError("calibrate led-geometry: only --virtual captures are implemented; a real rig "
                             "needs its mirror stage poses (docs/calibration.md)")
    nominal = load_rig(args.rig)
    true_rig = true_rig_from_spec(args.true_rig, nominal)
    leds = select_leds(nominal, args.every, args.board)
    print(f"calibrating {len(leds)} of {nominal.num_leds} LEDs of {nominal.name!r} "
          f"(true rig: {args.true_rig})")
    gen = run_virtual(nominal, true_rig, leds, scale=args.scale, binning=args.binning, seed=args.seed,
                      albedo=args.albedo, patch_frames=args.frames,
                      mirror_photometry=not args.no_mirror_photometry)
    last = ""
    try:
        while True:
            p = next(gen)
            if p.done == p.total or p.done % 50 == 0:
                line = f"  {p.stage}: {p.done}/{p.total} photographs"
                if line != last:
                    print(line, flush=True)
                    last = line
    except StopIteration as stop:
        cal = stop.value
    doc = cal.rig_document(nominal, f"{nominal.name} calibrated by lumistage calibrate led-geometry "
                           f"({len(cal.fits)} of {nominal.num_leds} LEDs measured)")
    save_rig_dict(doc, Path(args.out))
    fig = figures(nominal, true_rig, cal)
    for key, label, unit, factor in (("position_error_mm", "position", "mm", 1.0),
                                     ("normal_error_deg", "normal", "deg", 1.0),
                                     ("profile_error_rel", "Ψ", "%", 100.0),
                                     ("power_error_rel", "power", "%", 100.0)):
        s = fig[key]
        nominal_part = ""
        if key in fig["nominal"]:
            n = fig["nominal"][key]
            nominal_part = f"   (nominal rig: median {factor * n['median']:.3f} {unit})"
        print(f"{label:>9} error: median {factor * s['median']:.3f} {unit}, 95 % {factor * s['p95']:.3f}, "
              f"max {factor * s['max']:.3f}{nominal_part}")
    t = fig["triangulation_rms_mm"]
    print(f"triangulation line RMS: median {t['median']:.4f} mm; patch fit residual median "
          f"{100 * fig['patch_fit_residual_rel']['median']:.3f} % of the peak")
    for led, why in cal.unresolved.items():
        print(f"  LED {led} kept its nominal values: {why}")
    if args.report:
        Path(args.report).write_text(json.dumps(fig, indent=1) + "\n", encoding="utf-8")
    print(f"wrote {args.out} (rig hash {load_rig(args.out).hash[:12]}: models must be retrained for it)")
    return 0
