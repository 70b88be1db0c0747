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
    p.add_argument("--skip-end-to-end", action="store_true", help="only the decode figures")
    p.add_argument("--threads", type=int, default=0, help="torch threads (default: torch's choice)")
    p.add_argument("--json", action="store_true", help="print JSON")
    p.set_defaults(func=run)


def _time(fn, repeats: int, sync) -> float:  # type: ignore[no-untyped-def]
    import time

    fn()
    sync()
    best = float("inf")
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        sync()
        best = min(best, time.perf_counter() - t)
    return best


def measure_decode(model_name: str, batch: int, repeats: int, device: str) -> dict[str, float | str | int]:
    """Best-of-``repeats`` seconds of LdaeModel.decode and of the decoder MLP alone, same batch."""
    import torch

    from pipeline.ldae.modelio import load_model, rig_of_model
    from pipeline.synthesis import LumitexelStream

    model = load_model(model_name).to(device)
    rig = rig_of_model(model)
    _, lum = LumitexelStream(rig, batch, seed=0, device=device).next_batch()
    meas = model.measure(lum)
    code = meas - model.patterns_quantized() @ model.net.mean
    model.net.eval()

    def sync() -> None:
        if device.startswith("cuda"):
            torch.cuda.synchronize()

    def bare() -> None:
        with torch.no_grad():
            model.net.decoder(code)

    t_decode = _time(lambda: model.decode(meas), repeats, sync)
    t_bare = _time(bare, repeats, sync)
    return {"model": str(model.path.name), "rig": rig.name, "num_leds": rig.num_leds, "device": device,
            "batch": batch, "decode_lumitexels_per_s": batch / t_decode,
            "bare_decoder_lumitexels_per_s": batch / t_bare, "glue_fraction": 1.0 - t_bare / t_decode}


def measure_end_to_end(model_name: str, sample: str, resolution: int, binning: int, device: str
                       ) -> dict[str, float | int]:
    """Capture a small virtual session, then time reconstruct_session on it."""
    import tempfile
    import time
    from pathlib import Path

    from pipeline.acquisition.samples import load_sample
    from pipeline.demo import capture_virtual
    from pipeline.reconstruct import reconstruct_session
    from pipeline.rig import load_rig
    from pipeline.svbrdf import load_maps

    rig = load_rig("mini")
    with tempfile.TemporaryDirectory(prefix="lumistage-bench-") as tmp:
        folder = Path(tmp) / "session"
        for _ in capture_virtual(folder, rig, load_sample(sample, resolution), olat=False, model=model_name,
                          binning=binning, seed=0, cancel=None, stage="capture"):
            pass
        t, cpu = time.perf_counter(), time.process_time()
        out = reconstruct_session(folder, Path(tmp) / "maps", device=device)
        dt, dcpu = time.perf_counter() - t, time.process_time() - cpu
        pixels = int(load_maps(out).metadata["pixels_fitted"])
    return {"pixels": pixels, "seconds": dt, "pixels_per_s": pixels / dt, "cpu_seconds": dcpu,
            "pixels_per_cpu_s": pixels / max(dcpu, 1e-9)}


def run(args: argparse.Namespace) -> int:
    import torch

    from app.cli.common import print_json

    if args.threads:
        torch.set_num_threads(args.threads)
    device = "cuda" if torch.cuda.is_available() else "cpu"
    dec = measure_decode(args.model, args.batch, args.repeats, device)
    e2e = None if args.skip_end_to_end else measure_end_to_end(args.model, args.sample, args.resolution,
                                                               args.binning, device)
    if args.json:
        print_json({"decode": dec, "end_to_end": e2e, "threads": torch.get_num_threads()})
        return 0
    print(f"decode ({dec['model']}, {dec['num_leds']} LEDs, batch {dec['batch']}, {device}, "
          f"{torch.get_num_threads()} threads):")
    print(f"  LdaeModel.decode     {dec['decode_lumitexels_per_s']:>12.0f} lumitexels/s")
    print(f"  bare decoder forward {dec['bare_decoder_lumitexels_per_s']:>12.0f} lumitexels/s")
    print(f"  glue                 {100 * float(dec['glue_fraction']):>11.1f} % of decode time")
    if e2e is not None:
        print(f"reconstruct end to end ({args.sample}, {args.resolution}x{args.resolution} texels, binning "
              f"{args.binning}): {e2e['pixels']} pixels in {e2e['seconds']:.1f} s = "
              f"{e2e['pixels_per_s']:.1f} pixels/s (CPU time {e2e['cpu_seconds']:.1f} s = "
              f"{e2e['pixels_per_cpu_s']:.1f} pixels per CPU-second)")
    return 0
