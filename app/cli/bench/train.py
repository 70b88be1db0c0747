"""``lumistage bench train``: L-DAE training samples per second and the share spent in synthesis."""

from __future__ import annotations

import argparse


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("train", help="training samples/s and the synthesis share of a step")
    p.add_argument("--rig", action="append", help="rig(s) (default: mini and kang2018); repeatable")
    p.add_argument("--patterns", type=int, default=32, help="number of patterns (default 32)")
    p.add_argument("--batch", type=int, default=50, help="mini-batch size (default 50)")
    p.add_argument("--seconds", type=float, default=10.0, help="time per rig and device")
    p.add_argument("--device-torch", dest="torch_device", action="append",
                   help="device(s) (default: cpu, and cuda when present)")
    p.add_argument("--widths", action="append",
                   help="decoder width preset(s) or 10 comma-separated widths; repeatable (default: "
                   "the rig's default; 'all' for every preset)")
    p.add_argument("--mixed-precision", action=argparse.BooleanOptionalAction, default=True,
                   help="bfloat16 autocast on CUDA, as training uses (default on)")
    p.add_argument("--threads", type=int, help="torch CPU threads (default: torch's)")
    p.add_argument("--json", action="store_true", help="print JSON")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    import torch

    from app.cli.common import print_json
    from pipeline.bench.train import measure_training
    from pipeline.errors import LumistageError
    from pipeline.ldae.model import WIDTH_PRESETS

    if args.threads:
        torch.set_num_threads(args.threads)
    devices = args.torch_device or (["cpu", "cuda"] if torch.cuda.is_available() else ["cpu"])
    widths: list[str | None] = list(args.widths or [None])
    if "all" in widths:
        widths = list(WIDTH_PRESETS)
    try:
        rows = [measure_training(r, d, args.patterns, args.batch, args.seconds, w, args.mixed_precision)
                for r in (args.rig or ["mini", "kang2018"]) for w in widths for d in devices]
    except ValueError as exc:
        raise LumistageError(f"--widths: {exc}") from None
    if args.json:
        print_json(rows)
        return 0
    for r in rows:
        print(f"{r['rig']:<12} {r['widths']:<8} {r['device']:<5} #={r['num_patterns']:<3} "
              f"batch {r['batch']:<4} "
              f"{r['steps_per_s']:8.2f} steps/s {r['samples_per_s']:9.0f} samples/s  synthesis "
              f"{100 * r['synthesis_share']:5.1f}% of a step  ({r['parameters'] / 1e6:.1f} M weights, "
              f"{r['threads']} threads)")
    return 0
