"""``lumistage bench reconstruct``: decode throughput against the bare decoder, and end-to-end pixels/s."""

from __future__ import annotations

import argparse


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("reconstruct", help="decode lumitexels/s vs bare decoder; reconstruct pixels/s")
    p.add_argument("--model", default="mini-16", help="model name or folder (default mini-16)")
    p.add_argument("--batch", type=int, default=3 * 4096, help="measurements per decode call (default 12288)")
    p.add_argument("--repeats", type=int, default=10,
                   help="timed decode calls (default 10); with --workers: rounds of the end-to-end runs, "
                   "in turn, best of each (default 1 there)")
    p.add_argument("--sample", default="brushed-metal", help="sample of the end-to-end session")
    p.add_argument("--resolution", type=int, default=24, help="texels per side of the end-to-end run")
    p.add_argument("--binning", type=int, default=4, help="virtual camera binning of the end-to-end run")
    p.add_argument("--decode", default="luminance,rgb",
                   help="decode modes timed end to end, comma-separated (default luminance,rgb)")
    p.add_argument("--skip-end-to-end", action="store_true", help="only the decode figures")
    p.add_argument("--threads", type=int, default=0, help="torch threads (default: torch's choice)")
    p.add_argument("--workers", default=None, metavar="N,N",
                   help="instead: the end-to-end run in this process against LocalClusters of these worker "
                   "counts (same total threads), e.g. 1,2 (docs/distributed.md)")
    p.add_argument("--chunk", type=int, default=256,
                   help="chunk pixels of the --workers and --stages runs (default 256)")
    p.add_argument("--stages", action="store_true",
                   help="instead: the seconds of each stage (decode, geometry, fit, refinement, confidence) "
                   "of one chunk of the end-to-end session, best of --repeats")
    p.add_argument("--library-samples", type=int, default=100,
                   help="--workers: predict a library of this many full photographs (default 100)")
    p.add_argument("--predict-workers", default="1,8,64", help="--workers: worker counts predicted for")
    p.add_argument("--network-gbit", type=float, default=1.0,
                   help="--workers: the client's network link assumed by the prediction (default 1 Gbit/s)")
    p.add_argument("--json", action="store_true", help="print JSON")
    p.set_defaults(func=run)


def _counts(text: str, flag: str) -> list[int]:
    from pipeline.errors import LumistageError

    try:
        counts = [int(v) for v in text.split(",") if v.strip()]
    except ValueError:
        counts = []
    if not counts or any(c < 1 for c in counts):
        raise LumistageError(f"{flag}: expected worker counts like 1,2, got {text!r}")
    return counts


def run_workers(args: argparse.Namespace) -> int:
    import os

    from app.cli.common import print_json
    from pipeline.bench.distributed import FULL_PHOTO_PIXELS, measure_distributed, predict_library

    threads = args.threads or os.cpu_count() or 1
    res = measure_distributed(args.model, args.sample, args.resolution, args.binning, args.chunk,
                              _counts(args.workers, "--workers"), threads, args.decode.split(",")[-1],
                              args.repeats if args.repeats != 10 else 1)
    pred = predict_library(res, args.library_samples, FULL_PHOTO_PIXELS, _counts(args.predict_workers,
                           "--predict-workers"), args.network_gbit * 1e9 / 8)
    if args.json:
        print_json({"measured": res, "prediction": pred})
        return 0
    print(f"reconstruct {res['sample']} {res['resolution']}x{res['resolution']} texels, binning "
          f"{res['binning']}, {res['model']}, {res['decode']} decode, {res['pixels']} pixels in chunks of "
          f"{res['chunk']}, {threads} cores in all, best of {res['repeats']} rounds:")
    for r in res["rows"]:
        extra = "" if not r["workers"] else (
            f"  workers busy {100 * r['workers_busy']:.0f} %, cluster start "
            f"{r['cluster_start_seconds']:.1f} s, "
            f"worker peak {r['worker_peak_rss_bytes'] / 2**20:.0f} MiB, maps vs single: "
            + ("identical" if r["max_difference_of_range"] == 0 else
               f"differ by up to {r['max_difference_of_range']:.1e} of a map's range"))
        print(f"  {r['run']:<22} {r['seconds']:>7.1f} s  {r['pixels_per_s']:>8.1f} pixels/s  "
              f"{100 * r['ratio']:>6.1f} % of single  ({r['chunks']} chunks, {r['chunk_seconds_mean']:.2f} s "
              f"each, client {r['client_seconds']:.1f} s){extra}")
    print(f"  sent once: fit spec {res['spec_bytes'] / 2**20:.2f} MiB; per pixel: "
          f"{res['chunk_bytes_in_per_pixel']:.0f} B to a worker, "
          f"{res['chunk_bytes_out_per_pixel']:.0f} B back")
    c = res["client"]
    print(f"  client's own work: reading photographs {1e9 * c['read_s_per_image_pixel']:.1f} ns per image "
          f"pixel, saving chunks {1e6 * c['chunk_save_s_per_pixel']:.1f} us per pixel, writing maps "
          f"{1e6 * c['write_s_per_texel']:.1f} us per texel")
    print(f"predicted: {args.library_samples} samples x {FULL_PHOTO_PIXELS:,} pixels, one core a worker, "
          f"{args.network_gbit:g} Gbit/s at the client:")
    for p in pred:
        print(f"  {p['workers']:>4} workers: {p['hours']:>8.1f} h  (per sample: fit "
              f"{p['fit_s'] / 60:.1f} min, network {p['network_s'] / 60:.1f} min, client "
              f"{p['client_s'] / 60:.1f} min; limit: {p['limit']})")
    return 0


def run_stages(args: argparse.Namespace) -> int:
    import torch

    from app.cli.common import print_json
    from pipeline.bench.distributed import FULL_PHOTO_PIXELS
    from pipeline.bench.reconstruct import measure_stages

    device = "cuda" if torch.cuda.is_available() else "cpu"
    res = measure_stages(args.model, args.sample, args.resolution, args.binning, args.chunk, args.repeats,
                         device, args.decode.split(",")[-1].strip())
    if args.json:
        print_json(res)
        return 0
    total = res["seconds"]
    print(f"one chunk of {res['pixels']} pixels ({res['model']}, {res['sample']}, {res['decode']} decode, "
          f"{res['device']}, {res['threads']} threads), best of {args.repeats}:")
    for name, sec in res["stage_seconds"].items():
        print(f"  {name:<11} {sec:>7.3f} s  {100 * sec / total:>5.1f} %")
    hours = FULL_PHOTO_PIXELS / res["pixels_per_s"] / 3600
    print(f"  {'total':<11} {total:>7.3f} s = {res['pixels_per_s']:.1f} pixels/s; a full photograph's "
          f"{FULL_PHOTO_PIXELS:,} pixels at this rate: {hours:.2f} h")
    return 0


def run(args: argparse.Namespace) -> int:
    import torch

    from app.cli.common import print_json
    from pipeline.bench.distributed import FULL_PHOTO_PIXELS
    from pipeline.bench.reconstruct import measure_decode, measure_end_to_end
    from pipeline.errors import LumistageError
    from pipeline.reconstruct import DECODE_MODES

    if args.workers:
        return run_workers(args)
    if args.threads:
        torch.set_num_threads(args.threads)
    if args.stages:
        return run_stages(args)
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
              f"{row['cpu_seconds']:.1f} s = {row['pixels_per_cpu_s']:.1f} pixels per CPU-second); "
              f"a full photograph's {FULL_PHOTO_PIXELS:,} pixels at this rate: "
              f"{FULL_PHOTO_PIXELS / row['pixels_per_s'] / 3600:.2f} h")
    return 0
