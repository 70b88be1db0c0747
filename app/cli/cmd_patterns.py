"""``lumistage patterns export``: the 8-bit lighting patterns of a model, for the LED controller."""

from __future__ import annotations

import argparse


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser("patterns", help="export a model's lighting patterns (8-bit)",
                                   description="Lighting patterns of an L-DAE model.")
    sub = parser.add_subparsers(dest="patterns_command", metavar="ACTION", required=True)
    p = sub.add_parser("export", help="write patterns.npy (uint8), patterns.json and one PNG each",
                       description="Clamp the patterns to [0, 1], quantize to 8 bits (PWM), write "
                       "them with the encoded mean and one PNG per pattern on the unfolded layout; "
                       "reports L_auto with the float and the 8-bit patterns.")
    p.add_argument("model", help="model folder or shipped model name (mini-16, mini-16-pca)")
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--rig", help="rig name or file (default: the model's rig)")
    p.add_argument("--samples", type=int, default=2000, help="held-out lumitexels for L_auto")
    p.add_argument("--seed", type=int, default=2_000_003, help="seed of the held-out set")
    p.add_argument("--json", action="store_true", help="print the sidecar as JSON")
    p.set_defaults(func=run_export)


def run_export(args: argparse.Namespace) -> int:
    from app.cli.common import print_json
    from pipeline.ldae.modelio import load_model, rig_of_model
    from pipeline.ldae.patterns import export_patterns

    model = load_model(args.model)
    rig = rig_of_model(model, args.rig)
    doc = export_patterns(model, rig, args.out, samples=args.samples, seed=args.seed)
    if args.json:
        print_json(doc)
        return 0
    la = doc["l_auto"]
    print(f"wrote {doc['num_patterns']} patterns x {doc['num_leds']} LEDs to {args.out} "
          f"(patterns.npy, patterns.json, {len(doc['pngs'])} PNGs)")
    print(f"L_auto on {la['samples']} held-out lumitexels: float patterns {la['float_patterns']:.4f}, "
          f"8-bit patterns {la['uint8_patterns']:.4f}")
    return 0
