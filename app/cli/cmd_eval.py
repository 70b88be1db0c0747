"""``lumistage eval``: L_auto of a model and its baselines on fresh held-out lumitexels (Sec. 8.2)."""

from __future__ import annotations

import argparse


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "eval", help="L_auto of a model, its pseudo-inverse and PCA baselines, under noise",
        description="Evaluate L_auto on a fresh seeded held-out set for ldae, ldae_pinv, pca_pinv "
        "and (with --baseline) pca_decoder; float and 8-bit patterns, and Fig. 8 noise levels.")
    p.add_argument("model", help="model folder or shipped model name")
    p.add_argument("--baseline", help="PCA-encoder model (gives pca_decoder and its patterns)")
    p.add_argument("--rig", help="rig name or file (default: the model's rig)")
    p.add_argument("--samples", type=int, default=10_000, help="held-out lumitexels (default 10000)")
    p.add_argument("--seed", type=int, default=2_000_003, help="seed of the held-out set")
    p.add_argument("--kappas", default="0,0.01,0.02,0.05,0.1", help="noise levels (comma-separated)")
    p.add_argument("--json", action="store_true", help="print JSON")
    p.add_argument("--device-torch", dest="torch_device", default="auto", help="torch device")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from app.cli.common import print_json, torch_device
    from pipeline.errors import LumistageError
    from pipeline.ldae.evaluate import evaluate
    from pipeline.ldae.modelio import load_model, rig_of_model

    try:
        kappas = tuple(float(v) for v in args.kappas.split(",") if v.strip())
    except ValueError:
        raise LumistageError(f"--kappas: expected comma-separated numbers, got {args.kappas!r}") from None
    if args.samples < 1:
        raise LumistageError("--samples must be at least 1")
    device = torch_device(args.torch_device)
    model = load_model(args.model).to(device)
    rig = rig_of_model(model, args.rig)
    baseline = load_model(args.baseline, rig) if args.baseline else None
    doc = evaluate(model, rig, baseline, samples=args.samples, seed=args.seed, kappas=kappas)
    if args.json:
        print_json(doc)
        return 0
    print(f"L_auto on {doc['samples']} held-out lumitexels (seed {doc['seed']}), rig {rig.name}, "
          f"# = {doc['num_patterns']}")
    header = "strategy      float    8-bit  " + "  ".join(f"k={k:<5g}" for k in kappas)
    print(header)
    for name, row in doc["l_auto"].items():
        noise = "  ".join(f"{row['noise'][f'{k:g}']:7.3f}" for k in kappas)
        print(f"{name:<12} {row['float']:7.3f}  {row['uint8']:7.3f}  {noise}")
    return 0
