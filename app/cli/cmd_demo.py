"""``lumistage demo --out DIR``: the whole chain on the virtual rig, scored against ground truth."""

from __future__ import annotations

import argparse
from pathlib import Path

# pipeline.demo's defaults, repeated so that `lumistage --help` does not import torch
DEFAULT_SAMPLE, DEFAULT_RESOLUTION, DEFAULT_BINNING = "brushed-metal", 48, 2


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "demo", help="capture, reconstruct and score a built-in sample on the virtual rig",
        description="On the virtual rig (mini, or the paper's kang2018): capture a built-in sample under the "
        "rig's shipped patterns, "
        "reconstruct it, capture and fit the OLAT ground truth, render all three under novel point and disk "
        "lights and a novel view, and write DIR/report.json (PSNR, SSIM, parameter errors, seconds) and "
        "DIR/comparison.png. An interrupted demo resumes from what DIR holds.")
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--sample", default=DEFAULT_SAMPLE,
                   help=f"built-in sample (brushed-metal, glossy-checker, leather, woven-fabric) or maps "
                   f"folder (default {DEFAULT_SAMPLE})")
    p.add_argument("--rig", choices=("mini", "kang2018"), default="mini",
                   help="mini (640 LEDs, mini-16, OLAT over all LEDs) or kang2018 (the paper's 10,240 LEDs, "
                   "kang2018-32, OLAT over the 2,560 LEDs of kang2018-gt); default mini")
    p.add_argument("--model", default=None, help="model name or folder (default: the rig's shipped model); "
                   "it must be trained for --rig-file")
    p.add_argument("--true-rig", default=None,
                   help="the rig the virtual controller and camera really have: perturbed:SEED (the nominal "
                   "rig, LEDs moved 1-2 mm, tilted 1.5-2.5°, Ψ = cos^k, k in [0.3, 2], power ±5 %%) or a rig "
                   "file (default: the nominal rig)")
    p.add_argument("--rig-file", default=None,
                   help="the rig file the sessions record and the reconstruction believes, e.g. one from "
                   "`calibrate led-geometry` (default: the nominal rig)")
    p.add_argument("--decode", choices=("luminance", "rgb"), default=None,
                   help="decode mode of the reconstruction (default: reconstruct's)")
    p.add_argument("--resolution", type=int, default=DEFAULT_RESOLUTION,
                   help=f"texels per side of the sample maps (default {DEFAULT_RESOLUTION})")
    p.add_argument("--binning", type=int, default=None,
                   help=f"virtual camera binning (default {DEFAULT_BINNING} on mini, 20 on kang2018)")
    p.add_argument("--seed", type=int, default=0, help="camera noise seed")
    g = p.add_argument_group("sensor effects and corrections (docs/demo.md; all on by default)")
    g.add_argument("--sensor-effects", choices=("on", "off"), default="on",
                   help="virtual sensor black level, dark current, fixed-pattern noise, vignetting")
    g.add_argument("--no-dark-frames", action="store_true", help="do not subtract dark frames")
    g.add_argument("--no-flat-field", action="store_true", help="no flat field from the diffuse patch")
    g.add_argument("--no-saturation-mask", action="store_true",
                   help="fit saturated and below-floor measurements as if they were good")
    g.add_argument("--meter", choices=("per-pattern", "once"), default="per-pattern",
                   help="meter every pattern, or once on the first (the old behaviour)")
    g.add_argument("--max-frames", type=int, default=None,
                   help="a fixed bracket of this many frames per image (1: no HDR, highlights saturate)")
    p.add_argument("--device-torch", dest="torch_device", default="auto",
                   help="torch device: auto (CUDA when present), cpu, cuda")
    p.set_defaults(func=run)


def check_memory(args: argparse.Namespace) -> None:
    """Refuse, before anything is captured, a demo whose peak would exceed the memory budget."""
    from pipeline.acquisition.virtual_camera import BASIS_BUDGET_BYTES
    from pipeline.demo import DEMO_RIGS
    from pipeline.memory_budget import check_memory, demo_estimate, sample_texels
    from pipeline.physics.rig import load_rig
    from pipeline.reconstruct import DEFAULT_CHUNK_PIXELS, RAM_BUDGET_BYTES

    setup = DEMO_RIGS.get(args.rig)
    size = sample_texels(args.sample, args.resolution)
    if setup is None or size is None:  # the demo itself says what is wrong
        return
    rig = load_rig(setup.rig)
    binning = max(1, setup.binning if args.binning is None else args.binning)
    cam = rig.camera.intrinsics
    pixels = max(1, cam.width // binning) * max(1, cam.height // binning)
    olat_leds = load_rig(setup.olat_rig).num_leds if setup.olat_rig else rig.num_leds
    w, h = size
    estimate = demo_estimate(w * h, pixels, max(olat_leds, 32), rig.num_leds, DEFAULT_CHUNK_PIXELS,
                             RAM_BUDGET_BYTES, BASIS_BUDGET_BYTES)
    source = args.sample if (Path(args.sample) / "maps.json").exists() else f"--resolution {args.resolution}"
    check_memory(estimate, f"demo of {w:,} x {h:,} texels ({source}) on {rig.name}",
                 "use a lower --resolution or a larger --binning")


def run(args: argparse.Namespace) -> int:
    from app.cli.common import torch_device
    from pipeline.demo import SensorSetup, run_demo_steps

    check_memory(args)
    sensor = SensorSetup(sensor_effects=args.sensor_effects == "on", dark_frames=not args.no_dark_frames,
                         flat_field=not args.no_flat_field, saturation_mask=not args.no_saturation_mask,
                         meter=args.meter, max_frames=args.max_frames)
    for ev in run_demo_steps(args.out, args.sample, rig=args.rig, model=args.model,
                             resolution=args.resolution, binning=args.binning, seed=args.seed, sensor=sensor,
                             device=torch_device(args.torch_device), decode=args.decode,
                             true_rig=args.true_rig, rig_file=args.rig_file):
        per_image = ev.message.startswith(("image ", "reading image"))
        if not per_image or ev.done == ev.total or ev.done % 100 == 0:
            print(f"[{ev.stage}] {ev.done}/{ev.total} {ev.message}", flush=True)
    from pipeline.demo import read_report

    rep = read_report(f"{args.out}/report.json")
    believed, true = rep["rig_file"], rep["true_rig"]
    print(f"rig file {believed['name']!r} ({believed['path']}, hash {believed['hash'][:12]}); true rig "
          f"{true['name']!r} ({true['path']}, hash {true['hash'][:12]})")
    print(f"reconstruction: PSNR {rep['psnr_db_mean']:.2f} dB, SSIM {rep['ssim_mean']:.4f}; "
          f"OLAT fit: PSNR {rep['olat']['psnr_db_mean']:.2f} dB, SSIM {rep['olat']['ssim_mean']:.4f}; "
          f"{rep['seconds']['total']:.0f} s")
    val = rep.get("validation")
    if val:
        rv, ov = val["reconstruction"], val["olat"]
        print(f"validation ({val['photographs']} held-out photographs, no ground truth): reconstruction "
              f"PSNR {rv['psnr_db_mean']:.2f} dB, SSIM {rv['ssim_mean']:.4f}; OLAT fit PSNR "
              f"{ov['psnr_db_mean']:.2f} dB, SSIM {ov['ssim_mean']:.4f}")
    return 0
