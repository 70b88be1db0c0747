"""``lumistage bench synth``: lumitexel synthesis throughput."""

from __future__ import annotations

import argparse


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("synth", help="lumitexels per second and ns per LED evaluation")
    p.add_argument("--rig", action="append",
                   help="rig(s) to measure (default: kang2018 and mini); repeatable")
    p.add_argument("--batch", type=int, default=1000, help="points per batch")
    p.add_argument("--seconds", type=float, default=3.0, help="time to spend per rig")
    p.add_argument("--json", action="store_true", help="print JSON")
    p.set_defaults(func=run)


def measure(rig_name: str, batch: int, seconds: float, device: str) -> dict[str, float | str]:
    import time

    import torch

    from pipeline.rig import load_rig
    from pipeline.synthesis import LumitexelStream

    rig = load_rig(rig_name)
    stream = LumitexelStream(rig, batch, seed=0, device=device)
    stream.next_batch()  # warm up
    n, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds or n == 0:
        _, m = stream.next_batch()
        if device.startswith("cuda"):
            torch.cuda.synchronize()
        n += m.shape[0]
    dt = time.perf_counter() - t0
    return {"rig": rig_name, "num_leds": rig.num_leds, "device": device,
            "lumitexels_per_s": n / dt, "ns_per_led_evaluation": dt / (n * rig.num_leds) * 1e9}


def run(args: argparse.Namespace) -> int:
    import torch

    from app.cli.common import print_json

    torch.set_num_threads(max(1, torch.get_num_threads()))
    device = "cuda" if torch.cuda.is_available() else "cpu"
    rows = [measure(r, args.batch, args.seconds, device) for r in (args.rig or ["kang2018", "mini"])]
    if args.json:
        print_json(rows)
    else:
        for r in rows:
            print(f"{r['rig']:<12} {r['num_leds']:>6} LEDs  {r['lumitexels_per_s']:>10.0f} "
                  f"lumitexels/s  {r['ns_per_led_evaluation']:.2f} ns/LED evaluation ({device})")
    return 0
