"""``lumistage train``: train an L-DAE (or a PCA-encoder baseline) on synthetic lumitexels."""

from __future__ import annotations

import argparse


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "train", help="train lighting patterns and decoder (L-DAE) for a rig",
        description="Train an L-DAE on the online synthesis stream (Kang et al. 2018 Sec. 5, 7). "
        "Writes RUN/config.json, metrics.jsonl, loss.png, checkpoint/ and model/ (the best model). "
        "Ctrl-C leaves a checkpoint; --resume continues.")
    p.add_argument("--rig", default="mini", help="rig name or file (default mini)")
    p.add_argument("--patterns", type=int, default=16, help="number of lighting patterns #")
    p.add_argument("--out", required=True, help="run folder")
    p.add_argument("--steps", type=int, help="total iterations (default 300000, the paper's)")
    p.add_argument("--resume", action="store_true", help="continue the run in --out")
    p.add_argument("--encoder", choices=("learned", "pca"), default="learned",
                   help="learn the patterns (default) or fix them to PCA patterns (baseline)")
    p.add_argument("--batch", type=int, help="mini-batch size (default 50)")
    p.add_argument("--lr", type=float, help="learning rate (default 1e-4)")
    p.add_argument("--lr-final", type=float, help="learning rate of the last phase (default 1e-6)")
    p.add_argument("--lr-drop", type=float, help="fraction of steps before the drop (default 5/6)")
    p.add_argument("--widths", help="decoder widths: a preset (paper, wide, compact, tiny; docs/ldae.md) "
                   "or 10 comma-separated hidden widths (default: by rig size)")
    p.add_argument("--weights-storage", choices=("float32", "float16"),
                   help="how saved models store the decoder weights (default float32; float16 "
                   "halves the file, computation stays float32)")
    p.add_argument("--mixed-precision", action=argparse.BooleanOptionalAction, default=True,
                   help="bfloat16 autocast of the forward pass on CUDA (default on; no effect on the CPU)")
    p.add_argument("--seed", type=int, default=0, help="seed of the training stream and init")
    p.add_argument("--validation-size", type=int, help="held-out lumitexels (default 10000)")
    p.add_argument("--validate-every", type=int, help="steps between validations (default 2000)")
    p.add_argument("--checkpoint-every", type=int, help="steps between checkpoints (default 2000)")
    p.add_argument("--quantize-in-loop", action=argparse.BooleanOptionalAction, default=True,
                   help="train through the 8-bit patterns, straight-through (default on; "
                   "--no-quantize-in-loop is the paper's float training)")
    p.add_argument("--noise-in-loop", type=float, default=0.01,
                   help="relative Gaussian noise kappa on measurements during training (default "
                   "0.01; 0 is the paper's)")
    p.add_argument("--distribution", choices=("anisotropic", "isotropic"), default="anisotropic")
    p.add_argument("--export", action="append", default=[],
                   help="also write each best model to this folder (repeatable)")
    p.add_argument("--threads", type=int, help="torch CPU threads")
    p.add_argument("--device-torch", dest="torch_device", default="auto",
                   help="torch device: auto (CUDA when present), cpu, cuda ...")
    p.add_argument("--quiet", action="store_true", help="print validations only")
    p.set_defaults(func=run)


def config_from_args(args: argparse.Namespace):
    from pipeline.errors import LumistageError
    from pipeline.ldae.config import TrainConfig

    cfg = TrainConfig(rig=args.rig, num_patterns=args.patterns, seed=args.seed, encoder=args.encoder,
                      quantize_in_loop=args.quantize_in_loop, noise_in_loop=args.noise_in_loop,
                      distribution=args.distribution, device=args.torch_device,
                      mixed_precision=args.mixed_precision)
    if args.weights_storage:
        cfg.weights_storage = args.weights_storage
    for attr, name in (("steps", "steps"), ("batch", "batch_size"), ("lr", "lr"),
                       ("lr_final", "lr_final"), ("lr_drop", "lr_drop_fraction"),
                       ("validation_size", "validation_size"), ("validate_every", "validate_every"),
                       ("checkpoint_every", "checkpoint_every")):
        value = getattr(args, attr)
        if value is not None:
            setattr(cfg, name, value)
    if args.widths:
        from pipeline.ldae.model import parse_widths

        try:
            cfg.hidden_widths = list(parse_widths(args.widths))
        except ValueError as exc:
            raise LumistageError(f"--widths: {exc}") from None
    cfg.validate("command line")
    return cfg


def _interrupt_on_term() -> None:
    """SIGTERM (and SIGINT, which background jobs ignore) raise KeyboardInterrupt, so that
    the trainer writes its checkpoint before the process ends."""
    import signal

    def handler(signum, frame):
        raise KeyboardInterrupt

    signal.signal(signal.SIGTERM, handler)
    signal.signal(signal.SIGINT, handler)


def run(args: argparse.Namespace) -> int:
    import sys
    import time

    import torch

    from pipeline.ldae.train import format_duration, train

    if args.threads:
        torch.set_num_threads(args.threads)
    cfg = config_from_args(args)
    _interrupt_on_term()
    t0 = time.perf_counter()
    last = None
    for event in train(args.out, cfg, resume=args.resume, export_to=args.export, steps=args.steps):
        last = event
        if event.kind == "validation" or (event.kind == "progress" and not args.quiet):
            print(event.message, flush=True)
    elapsed = time.perf_counter() - t0
    print(f"done: {last.step if last else 0} steps in {format_duration(elapsed)}; best model in "
          f"{args.out}/model", file=sys.stdout)
    return 0
