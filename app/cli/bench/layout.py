"""``lumistage bench layout``: redraw time of the unfolded LED layout view (a pattern per redraw).

Measured on Qt's offscreen platform (no screen needed): each redraw is ``set_values`` with a
new pattern (colour mapping, painting the label image) plus a full ``repaint`` of the widget
at the size the studio gives it. The studio's target is 100 ms for the 10,240-LED rig.
"""

from __future__ import annotations

import argparse


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("layout", help="LED layout view redraw time (ms per new pattern)")
    p.add_argument("--rig", action="append", help="rig(s) (default: mini and kang2018); repeatable")
    p.add_argument("--redraws", type=int, default=30, help="redraws timed per rig (default 30)")
    p.add_argument("--size", default="900x600", help="widget size WxH in pixels (default 900x600)")
    p.add_argument("--json", action="store_true", help="print JSON")
    p.set_defaults(func=run)


def measure_layout_redraw(rig_name: str, redraws: int, width: int, height: int
                          ) -> dict[str, float | str | int]:
    import time

    import numpy as np

    from pipeline.physics.rig import load_rig
    from widgets.led_layout_view import LedLayoutView

    rig = load_rig(rig_name)
    view = LedLayoutView(rig)
    view.resize(width, height)
    view.show()
    gen = np.random.default_rng(0)
    patterns = gen.random((redraws + 1, rig.num_leds))
    times = []
    for i, values in enumerate(patterns):
        t = time.perf_counter()
        view.set_values(values)
        view.repaint()
        if i > 0:  # the first redraw builds the per-rig label image once
            times.append(time.perf_counter() - t)
    view.close()
    ms = np.array(times) * 1e3
    return {"rig": rig_name, "num_leds": rig.num_leds, "size": f"{width}x{height}", "redraws": len(ms),
            "median_ms": float(np.median(ms)), "max_ms": float(ms.max())}


def run(args: argparse.Namespace) -> int:
    from app.cli.common import print_json
    from app.studio.display import offscreen_when_headless
    from pipeline.errors import LumistageError

    try:
        width, height = (int(v) for v in args.size.lower().split("x"))
    except ValueError:
        raise LumistageError(f"--size: expected WxH, got {args.size!r}") from None
    offscreen_when_headless()
    from app.studio.application import qt_app

    qt_app()
    rigs = args.rig or ["mini", "kang2018"]
    rows = [measure_layout_redraw(r, max(1, args.redraws), width, height) for r in rigs]
    if args.json:
        print_json(rows)
        return 0
    for r in rows:
        print(f"{r['rig']:<12} {r['num_leds']:>6} LEDs at {r['size']}: median {r['median_ms']:.1f} ms, "
              f"max {r['max_ms']:.1f} ms per redraw over {r['redraws']} new patterns")
    return 0
