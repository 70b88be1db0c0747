"""``lumistage experiment figures``: train and evaluate what Figs. 5-8 and 12 need (slow)."""

from __future__ import annotations

import argparse


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser("experiment", help="reproduce the paper's evaluations (slow)",
                                   description="Experiments of Kang et al. 2018 Sec. 8.2.")
    sub = parser.add_subparsers(dest="experiment_command", metavar="EXPERIMENT", required=True)
    p = sub.add_parser("figures", help="Figs. 5, 6, 7, 8 and 12: trains, evaluates, writes tables/plots",
                       description="Train (resumably, in OUT/runs/) learned L-DAEs for each #, the PCA "
                       "baseline and the noise+quantization-in-the-loop variant; write figures.json, "
                       "figures.md and fig5/6/7/8/12.png to OUT.")
    p.add_argument("--rig", default="mini", help="rig (default mini)")
    p.add_argument("--out", required=True, help="output folder (runs are kept and resumed)")
    p.add_argument("--steps", type=int, default=20_000, help="training steps per run (default 20000)")
    p.add_argument("--batch", type=int, default=50, help="mini-batch size (default 50)")
    p.add_argument("--counts", default="4,8,16,32", help="numbers of patterns for Fig. 7")
    p.add_argument("--main", type=int, default=16, help="# of Figs. 5, 6 and 8 (default 16)")
    p.add_argument("--kappa-in-loop", type=float, default=0.01, help="noise of the in-loop variant")
    p.add_argument("--samples", type=int, default=10_000, help="held-out lumitexels (default 10000)")
    p.add_argument("--validate-every", type=int, default=2_000, help="steps between validations")
    p.add_argument("--threads", type=int, help="torch CPU threads")
    p.add_argument("--device-torch", dest="torch_device", default="auto", help="torch device")
    p.set_defaults(func=run)
    r = sub.add_parser("refine-noise", help="sweep the refinement's stop level over finished demo runs",
                       description="Reconstruct the sessions of finished `lumistage demo` folders again "
                       "without refinement and with each --noise level, and print mean PSNR / SSIM of "
                       "the demo's novel renders (docs/reconstruction.md).")
    r.add_argument("demo_dirs", nargs="+", help="demo output folders")
    r.add_argument("--noise", default="0,0.005,0.01,0.015,0.02", help="comma-separated noise levels")
    r.add_argument("--out", required=True, help="folder for the maps of every setting")
    r.add_argument("--json", action="store_true", help="print the table as JSON")
    r.set_defaults(func=run_refine_noise)
    d = sub.add_parser("decode-modes", help="luminance (one decode per pixel) against RGB decode",
                       description="Reconstruct the sessions of finished `lumistage demo` folders with "
                       "each decode mode, with and without refinement, and print time, mean PSNR and SSIM "
                       "of the demo's novel renders (docs/reconstruction.md).")
    d.add_argument("demo_dirs", nargs="+", help="demo output folders")
    d.add_argument("--out", required=True, help="folder for the maps of every setting")
    d.add_argument("--json", action="store_true", help="print the table as JSON")
    d.set_defaults(func=run_decode_modes)
    v = sub.add_parser("validation-ranking", help="do validation photographs rank reconstructions as ground "
                       "truth does (virtual rig)",
                       description="Capture one sample under the mini-16, mini-16-pca and briefly trained "
                       "models (with validation photographs), reconstruct it several ways, spoil one copy "
                       "three ways, and score every maps folder by ground truth and by lumistage validate; "
                       "print the Spearman and Pearson correlations, write ranking.json and ranking.png "
                       "(docs/reconstruction.md). Resumable.")
    v.add_argument("--out", required=True, help="output folder")
    v.add_argument("--sample", default="brushed-metal", help="built-in sample (default brushed-metal)")
    v.add_argument("--resolution", type=int, default=32, help="texels per side (default 32)")
    v.add_argument("--binning", type=int, default=2, help="virtual camera binning (default 2)")
    v.add_argument("--train-steps", default="150", help="comma-separated steps of briefly trained models "
                   "(default 150; empty: none)")
    v.add_argument("--seed", type=int, default=0, help="camera noise and validation-light seed")
    v.set_defaults(func=run_validation_ranking)
    li = sub.add_parser("lobe-identifiability", help="do a model's patterns pin a lobe down under noise",
                        description="Render points of a known material, measure them through each model's "
                        "uint8 patterns with relative noise, refine against the measurements from the "
                        "ground truth (no decoder) and print how far the lobe moves; the OLAT fit of the "
                        "same points beside it (docs/reconstruction.md).")
    li.add_argument("--model", default="kang2018-32,kang2018-32-pca",
                    help="comma-separated models of one rig (default kang2018-32,kang2018-32-pca)")
    li.add_argument("--material", default="checker-cream,checker-red,brushed-disc,brushed-surround",
                    help="comma-separated names (checker-cream, checker-red, brushed-disc, brushed-surround) "
                    "or rho_d:rho_s:alpha_x:alpha_y")
    li.add_argument("--noise", default="0,0.003,0.012", help="comma-separated relative noise levels")
    li.add_argument("--points", type=int, default=48, help="points per material (default 48)")
    li.add_argument("--seed", type=int, default=0, help="positions and noise seed")
    li.add_argument("--no-olat", dest="olat", action="store_false", help="skip the OLAT fit")
    li.add_argument("--isotropic-test", action="store_true",
                    help="also refine with the reconstruction's isotropy test (stop \"stop 1 %% + test\")")
    li.add_argument("--json", action="store_true", help="print the rows as JSON")
    li.set_defaults(func=run_lobe_identifiability)
    c = sub.add_parser("confidence-calibration", help="predicted uncertainty against actual error (virtual)",
                       description="Bin the texels of maps folders reconstructed from virtual sessions by "
                       "their predicted standard deviation (normal_std.exr, alpha_log_std.exr) and compare "
                       "with the actual error against the ground truth; write calibration.json and "
                       "calibration.png (docs/reconstruction.md).")
    c.add_argument("maps", nargs="+", help="maps folders (lumistage reconstruct of virtual sessions)")
    c.add_argument("--out", required=True, help="output folder")
    c.add_argument("--bins", type=int, default=8, help="equal-count bins (default 8)")
    c.set_defaults(func=run_confidence_calibration)


def run_lobe_identifiability(args: argparse.Namespace) -> int:
    from app.cli.common import print_json
    from pipeline.errors import LumistageError
    from pipeline.experiments.lobe_identifiability import identifiability

    try:
        noises = [float(v) for v in args.noise.split(",")]
    except ValueError:
        raise LumistageError(f"--noise: expected comma-separated numbers, got {args.noise!r}") from None
    materials = [m for m in args.material.split(",") if m.strip()]
    rows = identifiability([m for m in args.model.split(",") if m.strip()], materials, noises,
                           args.points, args.seed, args.olat, log=lambda s: print(s, flush=True),
                           isotropic_test=args.isotropic_test)
    if args.json:
        print_json(rows)
    return 0


def run_validation_ranking(args: argparse.Namespace) -> int:
    from pipeline.errors import LumistageError
    from pipeline.experiments.validation_ranking import ranking

    try:
        steps = tuple(int(v) for v in args.train_steps.split(",") if v.strip())
    except ValueError:
        raise LumistageError(f"--train-steps: expected comma-separated integers, got {args.train_steps!r}"
                             ) from None
    if any(s < 1 for s in steps):
        raise LumistageError("--train-steps: every number of steps must be >= 1")
    ranking(args.out, args.sample, args.resolution, args.binning, args.seed, steps,
            log=lambda s: print(s, flush=True))
    return 0


def run_confidence_calibration(args: argparse.Namespace) -> int:
    from pipeline.errors import LumistageError
    from pipeline.experiments.confidence_calibration import calibration

    if args.bins < 1:
        raise LumistageError(f"--bins: {args.bins} must be >= 1")
    calibration(args.maps, args.out, args.bins, log=lambda s: print(s, flush=True))
    return 0


def run_decode_modes(args: argparse.Namespace) -> int:
    from app.cli.common import print_json
    from pipeline.experiments.decode_modes import compare_decode_modes

    table = compare_decode_modes(args.demo_dirs, args.out, log=lambda s: print(s, flush=True))
    if args.json:
        print_json(table)
    return 0


def run_refine_noise(args: argparse.Namespace) -> int:
    from app.cli.common import print_json
    from pipeline.errors import LumistageError
    from pipeline.experiments.refine_noise import sweep

    try:
        noises = [float(v) for v in args.noise.split(",")]
    except ValueError:
        raise LumistageError(f"--noise: expected comma-separated numbers, got {args.noise!r}") from None
    table = sweep(args.demo_dirs, noises, args.out, log=lambda s: print(s, flush=True))
    if args.json:
        print_json(table)
    return 0


def run(args: argparse.Namespace) -> int:
    import torch

    from pipeline.errors import LumistageError
    from pipeline.experiments.ldae_figures import figures
    from pipeline.ldae.config import TrainConfig
    from pipeline.physics.rig import load_rig

    if args.threads:
        torch.set_num_threads(args.threads)
    try:
        counts = tuple(int(v) for v in args.counts.split(","))
    except ValueError:
        raise LumistageError(f"--counts: expected comma-separated integers, got {args.counts!r}") from None
    if args.main not in counts:
        raise LumistageError(f"--main {args.main} must be one of --counts {args.counts}")
    rig = load_rig(args.rig)
    base = TrainConfig(rig=args.rig, steps=args.steps, batch_size=args.batch, device=args.torch_device,
                       validate_every=min(args.validate_every, args.steps),
                       checkpoint_every=min(args.validate_every, args.steps))
    base.validate("command line")
    result = figures(rig, args.out, base, counts, args.main, args.kappa_in_loop, args.samples,
                     log=lambda s: print(s, flush=True))
    from pipeline.experiments.ldae_figures import markdown

    print(markdown(result))
    return 0
