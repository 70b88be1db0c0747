"""``lumistage bench synth``: lumitexel synthesis throughput."""

from __future__ import annotations

import argparse


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("synth", help="lumitexels per second and ns per LED evaluation")
    p.add_argument("--rig", action="append",
                   help="rig(s) to measure (default: kang2018 and mini); repeatable")
    p.add_argument("--batch", type=int, default=1000, help="points per batch")
    p.add_argument("--seconds", type=float, default=3.0, help="time to spend per rig")
    p.add_argument("--json", action="store_true", help="print JSON")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    import torch

    from app.cli.common import print_json
    from pipeline.bench.synth import measure_synthesis

    torch.set_num_threads(max(1, torch.get_num_threads()))
    device = "cuda" if torch.cuda.is_available() else "cpu"
    rigs = args.rig or ["kang2018", "mini"]
    rows = [measure_synthesis(r, args.batch, args.seconds, device) for r in rigs]
    if args.json:
        print_json(rows)
    else:
        for r in rows:
            print(f"{r['rig']:<12} {r['num_leds']:>6} LEDs  {r['lumitexels_per_s']:>10.0f} "
                  f"lumitexels/s  {r['ns_per_led_evaluation']:.2f} ns/LED evaluation ({device})")
    return 0
