"""``lumistage bench memory``: peak memory of reconstructing a large capture (512 x 512 on kang2018)."""

from __future__ import annotations

import argparse


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("memory", help="peak RSS of reconstruct on a large synthetic capture",
                       description="Write an untrained model of the rig's full architecture and a "
                       "complete SIZE x SIZE patterns session, reconstruct its first CHUNKS chunks "
                       "and print the peak resident memory of the process.")
    p.add_argument("--rig", default="kang2018", help="rig (default kang2018)")
    p.add_argument("--patterns", type=int, default=32, help="number of patterns (default 32)")
    p.add_argument("--size", type=int, default=512, help="image width and height (default 512)")
    p.add_argument("--chunks", type=int, default=2, help="chunks to reconstruct (default 2; 0: all of them)")
    p.add_argument("--model", default=None,
                   help="a trained model (e.g. kang2018-32) instead of an untrained one: its patterns, every "
                   "pixel a random material at its own plane point, for timing a whole reconstruction")
    p.add_argument("--chunk", type=int, default=2048, help="pixels per chunk (default 2048)")
    p.add_argument("--widths", default=None,
                   help="decoder widths: a preset (paper, wide, compact, tiny) or 10 widths (default: the "
                   "rig's default decoder)")
    p.add_argument("--out", default=None, help="work folder (default: a temporary one, removed)")
    p.add_argument("--threads", type=int, default=0, help="torch threads (default: torch's)")
    p.add_argument("--device-torch", dest="torch_device", default="cpu", help="cpu, cuda, auto")
    p.add_argument("--json", action="store_true", help="print JSON")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    import tempfile
    from pathlib import Path

    import torch

    from app.cli.common import print_json, torch_device
    from pipeline.bench.memory import measure

    if args.threads:
        torch.set_num_threads(args.threads)
    with tempfile.TemporaryDirectory(prefix="lumistage-mem-") as tmp:
        folder = Path(args.out) if args.out else Path(tmp)
        r = measure(folder, args.rig, args.patterns, args.size, args.chunks, args.chunk,
                    torch_device(args.torch_device), log=lambda s: print(s, flush=True), widths=args.widths,
                    model_name=args.model)
    if args.json:
        print_json(r)
    else:
        print(f"{r['rig']}, {r['size']}x{r['size']} px, {r['num_patterns']} patterns: peak RSS "
              f"{r['peak_rss_mib']:.0f} MiB ({r['rss_mib_at_start']:.0f} MiB after imports and the "
              f"fitting kernels' warm-up, {r['kernels_warm_up_s']:.0f} s), "
              f"{r['pixels_fitted']} of {r['pixels_to_fit']} pixels fitted, "
              f"{r['pixels_per_s']:.1f} px/s in {r['seconds_reconstructing']:.0f} s")
    return 0
