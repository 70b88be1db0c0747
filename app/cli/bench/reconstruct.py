"""``lumistage bench reconstruct``: decode throughput against the bare decoder, and end-to-end pixels/s."""

from __future__ import annotations

import argparse


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("reconstruct", help="decode lumitexels/s vs bare decoder; reconstruct pixels/s")
    p.add_argument("--model", default="mini-16", help="model name or folder (default mini-16)")
    p.add_argument("--batch", type=int, default=3 * 4096, help="measurements per decode call (default 12288)")
    p.add_argument("--repeats", type=int, default=10, help="timed decode calls (default 10)")
    p.add_argument("--sample", default="brushed-metal", help="sample of the end-to-end session")
    p.add_argument("--resolution", type=int, default=24, help="texels per side of the end-to-end run")
    p.add_argument("--binning", type=int, default=4, help="virtual camera binning of the end-to-end run")
    p.add_argument("--decode", default="luminance,rgb",
                   help="decode modes timed end to end, comma-separated (default luminance,rgb)")
    p.add_argument("--skip-end-to-end", action="store_true", help="only the decode figures")
    p.add_argument("--threads", type=int, default=0, help="torch threads (default: torch's choice)")
    p.add_argument("--json", action="store_true", help="print JSON")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    import torch

    from app.cli.common import print_json
    from pipeline.bench.reconstruct import measure_decode, measure_end_to_end
    from pipeline.errors import LumistageError
    from pipeline.reconstruct import DECODE_MODES

    if args.threads:
        torch.set_num_threads(args.threads)
    device = "cuda" if torch.cuda.is_available() else "cpu"
    decodes = tuple(v.strip() for v in args.decode.split(",") if v.strip())
    if not decodes or any(d not in DECODE_MODES for d in decodes):
        raise LumistageError(f"--decode: expected modes among {', '.join(DECODE_MODES)}, got {args.decode!r}")
    dec = measure_decode(args.model, args.batch, args.repeats, device)
    e2e = None if args.skip_end_to_end else measure_end_to_end(args.model, args.sample, args.resolution,
                                                               args.binning, device, decodes)
    if args.json:
        print_json({"decode": dec, "end_to_end": e2e, "threads": torch.get_num_threads()})
        return 0
    print(f"decode ({dec['model']}, {dec['num_leds']} LEDs, batch {dec['batch']}, {device}, "
          f"{torch.get_num_threads()} threads):")
    print(f"  LdaeModel.decode     {dec['decode_lumitexels_per_s']:>12.0f} lumitexels/s")
    print(f"  bare decoder forward {dec['bare_decoder_lumitexels_per_s']:>12.0f} lumitexels/s")
    print(f"  glue                 {100 * float(dec['glue_fraction']):>11.1f} % of decode time")
    if "int8_bare_decoder_lumitexels_per_s" in dec:
        print(f"  int8 dynamic (torch) {dec['int8_bare_decoder_lumitexels_per_s']:>12.0f} lumitexels/s, "
              f"error up to {100 * float(dec['int8_max_error_of_range']):.2f} % of the output range "
              f"(mean {100 * float(dec['int8_mean_error_of_range']):.3f} %)")
    for row in e2e or []:
        print(f"reconstruct end to end, {row['decode']} decode ({args.sample}, {args.resolution}x"
              f"{args.resolution} texels, binning {args.binning}): {row['pixels']} pixels in "
              f"{row['seconds']:.1f} s = {row['pixels_per_s']:.1f} pixels/s (CPU time "
              f"{row['cpu_seconds']:.1f} s = {row['pixels_per_cpu_s']:.1f} pixels per CPU-second)")
    return 0
