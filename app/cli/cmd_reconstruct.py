"""``lumistage reconstruct SESSION --out MAPS``: decode and fit a capture session into SVBRDF maps."""

from __future__ import annotations

import argparse

DEFAULT_CHUNK_PIXELS = 2048  # pipeline.reconstruct's, repeated so that `--help` does not import torch


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "reconstruct", help="decode and fit a session into SVBRDF maps",
        description="Read a capture session (and its calibration), decode every needed pixel's RGB "
        "lumitexel with the session's model (OLAT sessions are fitted directly), fit anisotropic GGX and "
        "a local frame, and write a maps folder. Work is saved per chunk under MAPS/.partial, so running "
        "the same command again after an interruption resumes.")
    p.add_argument("session", help="session folder (manifest.json)")
    p.add_argument("--out", required=True, help="maps folder to write")
    p.add_argument("--resolution", type=int, default=None,
                   help="texels per side (default: the ground truth's grid for a virtual session, else "
                   "about one texel per camera pixel)")
    p.add_argument("--chunk", type=int, default=DEFAULT_CHUNK_PIXELS,
                   help=f"pixels decoded and fitted per chunk (default {DEFAULT_CHUNK_PIXELS})")
    p.add_argument("--restart", action="store_true", help="discard saved partial results and start over")
    p.add_argument("--device-torch", dest="torch_device", default="auto",
                   help="torch device: auto (CUDA when present), cpu, cuda")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from app.cli.common import torch_device
    from pipeline.reconstruct import reconstruct_steps

    for ev in reconstruct_steps(args.session, args.out, device=torch_device(args.torch_device),
                                chunk_pixels=args.chunk, resume=not args.restart, resolution=args.resolution):
        print(f"[{ev.stage} {ev.done}/{ev.total}] {ev.message}", flush=True)
    return 0
