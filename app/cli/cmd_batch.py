"""``lumistage batch reconstruct SESSION... --out-root DIR``: many sessions, one progress display."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from app.cli.cluster_args import add_cluster_args
from app.cli.cmd_reconstruct import DECODE_MODES, DEFAULT_CHUNK_PIXELS, DEFAULT_DECODE, DEFAULT_NOISE


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser("batch", help="reconstruct or validate many sessions (a Dask cluster or here)",
                              description="Batch jobs over many sessions (docs/distributed.md).")
    sub = p.add_subparsers(dest="batch_command", metavar="JOB", required=True)
    r = sub.add_parser(
        "reconstruct", help="reconstruct many sessions into OUT_ROOT/<session name>",
        description="Reconstruct each SESSION into OUT_ROOT/<its folder name> (as lumistage reconstruct), "
        "one after the other on the same cluster (--workers / --scheduler) or in this process, with "
        "progress per session and overall. A session that fails is named and the others go on; the "
        "batch ends with a summary table and OUT_ROOT/batch-report.json. Running it again skips the "
        "sessions already complete with the same options and resumes an interrupted one.")
    r.add_argument("sessions", nargs="+", metavar="SESSION", help="session folders")
    r.add_argument("--out-root", required=True, help="folder that receives one maps folder per session")
    r.add_argument("--resolution", type=int, default=None, help="texels per side (as reconstruct)")
    r.add_argument("--chunk", type=int, default=DEFAULT_CHUNK_PIXELS,
                   help=f"pixels decoded and fitted per chunk (default {DEFAULT_CHUNK_PIXELS})")
    r.add_argument("--no-refine", dest="refine", action="store_false", help="as reconstruct --no-refine")
    r.add_argument("--noise", type=float, default=DEFAULT_NOISE,
                   help=f"as reconstruct (default {DEFAULT_NOISE})")
    r.add_argument("--decode", choices=DECODE_MODES, default=DEFAULT_DECODE, help="as reconstruct")
    r.add_argument("--always-anisotropic", dest="isotropic_test", action="store_false",
                   help="as reconstruct --always-anisotropic")
    r.add_argument("--restart", action="store_true",
                   help="redo every session, complete ones included, from the start")
    r.add_argument("--device-torch", dest="torch_device", default="auto",
                   help="torch device: auto (CUDA when present), cpu, cuda; on a cluster, each worker's")
    add_cluster_args(r)
    r.set_defaults(func=run_reconstruct)
    v = sub.add_parser(
        "validate", help="score each session's maps under OUT_ROOT against its validation photographs",
        description="For each SESSION, validate OUT_ROOT/<its folder name> (the maps batch reconstruct "
        "wrote) against the session's held-out validation photographs, as lumistage validate: "
        "validation.json and validation.png go into each maps folder. Ends with a table (worst first "
        "in OUT_ROOT/batch-validate-report.json's ranking); a session that fails is named and the "
        "others go on.")
    v.add_argument("sessions", nargs="+", metavar="SESSION", help="session folders")
    v.add_argument("--out-root", required=True, help="the folder batch reconstruct wrote the maps into")
    v.add_argument("--device-torch", dest="torch_device", default="auto",
                   help="torch device: auto (CUDA when present), cpu, cuda")
    v.set_defaults(func=run_validate)


def _clock(seconds: float | None) -> str:
    if seconds is None:
        return "--:--:--"
    s = round(seconds)
    return f"{s // 3600}:{s // 60 % 60:02d}:{s % 60:02d}"


def summary_table(outcomes) -> str:
    rows = [("session", "status", "pixels", "seconds", "detail")]
    for o in outcomes:
        detail = o.error or (o.out if o.status in ("done", "skipped") else "")
        rows.append((o.session, o.status, "" if o.pixels is None else f"{o.pixels:,}", f"{o.seconds:.1f}",
                     detail))
    widths = [max(len(r[i]) for r in rows) for i in range(4)]
    return "\n".join("  ".join(c.ljust(w) for c, w in zip(r[:4], widths, strict=True)) + "  " + r[4]
                     for r in rows)


def validation_table(outcomes) -> str:
    rows = [("session", "status", "photos", "PSNR mean", "PSNR min", "SSIM", "seconds")]
    for o in outcomes:
        def num(x, fmt):
            return "" if x is None else format(x, fmt)

        rows.append((o.session, o.status, num(o.photographs, "d"), num(o.psnr_db_mean, ".2f"),
                     num(o.psnr_db_min, ".2f"), num(o.ssim_mean, ".4f"), f"{o.seconds:.1f}"))
    widths = [max(len(r[i]) for r in rows) for i in range(len(rows[0]))]
    lines = ["  ".join(c.ljust(w) for c, w in zip(r, widths, strict=True)) for r in rows]
    return "\n".join(lines + [f"{o.session}: {o.error}" for o in outcomes if o.error])


def run_validate(args: argparse.Namespace) -> int:
    from app.cli.common import torch_device
    from pipeline.batch_validate import REPORT_NAME, batch_validate_steps

    outcomes: list = []
    for i, o, everyone in batch_validate_steps(args.sessions, args.out_root, torch_device(args.torch_device)):
        outcomes = everyone
        what = (f"PSNR {o.psnr_db_mean:.2f} dB, SSIM {o.ssim_mean:.4f} over {o.photographs} photographs"
                if o.status == "done" else o.error)
        print(f"[{i + 1}/{len(args.sessions)} {Path(o.session).name} {o.status}] {what}", flush=True)
    print(validation_table(outcomes))
    print(f"report {Path(args.out_root) / REPORT_NAME}")
    failed = [o for o in outcomes if o.status == "failed"]
    if failed:
        print(f"lumistage: error: {len(failed)} of {len(outcomes)} sessions failed validation: "
              + "; ".join(f"{o.session} ({o.error})" for o in failed), file=sys.stderr)
        return 1
    return 0


def run_reconstruct(args: argparse.Namespace) -> int:
    from app.cli.cluster_args import runner_for
    from app.cli.common import torch_device
    from pipeline.batch import BatchOptions, batch_reconstruct_steps

    device = args.torch_device if args.workers or args.scheduler else torch_device(args.torch_device)
    with runner_for(args, device) as (runner, client_device):
        opts = BatchOptions(device=client_device, chunk_pixels=args.chunk, resolution=args.resolution,
                            refine=args.refine, noise=args.noise, decode=args.decode, restart=args.restart,
                            isotropic_test=args.isotropic_test)
        final = None
        for ev in batch_reconstruct_steps(args.sessions, args.out_root, opts, runner):
            if ev.stage == "summary":
                final = ev
                break
            this = f"{ev.done}/{ev.total}" if ev.total else ""
            print(f"[{ev.index + 1}/{ev.count} {ev.name} {ev.stage} {this}] overall {100 * ev.overall:.0f}% "
                  f"ETA {_clock(ev.eta_s)}: {ev.message}", flush=True)
    assert final is not None
    print(summary_table(final.outcomes))
    print(final.message)
    failed = [o for o in final.outcomes if o.status == "failed"]
    if failed:
        print(f"lumistage: error: {len(failed)} of {len(final.outcomes)} sessions failed: "
              + "; ".join(f"{o.session} ({o.error})" for o in failed), file=sys.stderr)
        return 1
    return 0
