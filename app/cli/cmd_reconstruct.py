"""``lumistage reconstruct SESSION --out MAPS``: decode and fit a capture session into SVBRDF maps."""

from __future__ import annotations

import argparse

from app.cli.cluster_args import add_cluster_args

# pipeline.reconstruct's and pipeline.fit.refine's, repeated so that `--help` does not import torch
DEFAULT_CHUNK_PIXELS = 2048
DEFAULT_NOISE = 0.01
DECODE_MODES = ("luminance", "rgb")
DEFAULT_DECODE = "rgb"


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "reconstruct", help="decode and fit a session into SVBRDF maps",
        description="Read a capture session (and its calibration), decode every needed pixel's RGB "
        "lumitexel with the session's model (OLAT sessions are fitted directly), fit anisotropic GGX and "
        "a local frame, refine the fit against the photographs themselves, and write a maps folder. "
        "Work is saved per chunk under MAPS/.partial, so running "
        "the same command again after an interruption resumes. The maps replace MAPS whole at the end "
        "(never a mix of two runs); one reconstruction writes MAPS at a time; a job whose estimated "
        "memory exceeds the budget (LUMISTAGE_MEMORY_LIMIT, else 80% of the available memory) is refused "
        "before it starts (docs/reliability.md).")
    p.add_argument("session", help="session folder (manifest.json)")
    p.add_argument("--out", required=True, help="maps folder to write")
    p.add_argument("--resolution", type=int, default=None,
                   help="texels per side (default: the ground truth's grid for a virtual session, else "
                   "about one texel per camera pixel)")
    p.add_argument("--chunk", type=int, default=DEFAULT_CHUNK_PIXELS,
                   help=f"pixels decoded and fitted per chunk (default {DEFAULT_CHUNK_PIXELS})")
    p.add_argument("--no-refine", dest="refine", action="store_false",
                   help="fit the decoded lumitexels only (Kang et al. 2018), without the refinement "
                   "against the photographs")
    p.add_argument("--noise", type=float, default=DEFAULT_NOISE,
                   help="relative noise of the measurements, where the refinement stops "
                   f"(default {DEFAULT_NOISE})")
    p.add_argument("--always-anisotropic", dest="isotropic_test", action="store_false",
                   help="fit every lobe anisotropic; by default the refinement keeps an isotropic lobe "
                   "wherever the anisotropic one does not fit the photographs significantly better "
                   "(a likelihood-ratio test at 5%%; for materials known to be brushed or woven)")
    p.add_argument("--decode", choices=DECODE_MODES, default=DEFAULT_DECODE,
                   help="luminance: decode each pixel once and take its colour from the photographs; "
                   f"rgb: decode each colour channel (default {DEFAULT_DECODE})")
    p.add_argument("--restart", action="store_true", help="discard saved partial results and start over")
    p.add_argument("--device-torch", dest="torch_device", default="auto",
                   help="torch device: auto (CUDA when present), cpu, cuda; on a cluster, each worker's")
    add_cluster_args(p)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from app.cli.cluster_args import runner_for
    from app.cli.common import torch_device
    from pipeline.reconstruct import reconstruct_steps

    device = args.torch_device if args.workers or args.scheduler else torch_device(args.torch_device)
    with runner_for(args, device) as (runner, client_device):
        for ev in reconstruct_steps(args.session, args.out, device=client_device, chunk_pixels=args.chunk,
                                    resume=not args.restart, resolution=args.resolution, refine=args.refine,
                                    noise=args.noise, decode=args.decode, runner=runner,
                                    isotropic_test=args.isotropic_test):
            print(f"[{ev.stage} {ev.done}/{ev.total}] {ev.message}", flush=True)
    from pipeline.acquisition.session import Session
    from pipeline.maps.confidence import load_confidence, summary_text
    from pipeline.maps.svbrdf import load_maps

    maps = load_maps(args.out)
    confidence = load_confidence(args.out, maps.shape)
    if confidence is not None:
        print(summary_text(confidence, maps.mask))
    session = Session.open(args.session)
    if session.validation_count:  # what to run next (docs/validation.md)
        print(f"next: lumistage validate {args.session} {args.out} (the session holds "
              f"{session.validation_count} validation photographs)")
    else:
        print(f"no validation photographs to check these maps against; add some without retaking "
              f"anything: lumistage capture --resume --out {args.session} --validation 8")
    return 0
