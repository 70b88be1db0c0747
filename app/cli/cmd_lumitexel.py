"""``lumistage lumitexel``: render lumitexels for given points and BRDFs."""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path
from typing import Any

from pipeline.errors import FileFormatError, LumistageError

FIELDS = {"position": 3, "normal": 3, "tangent": 3, "rho_d": 1, "rho_s": 1, "alpha_x": 1,
          "alpha_y": 1}


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "lumitexel", help="render lumitexels (Eq. 1) for points given in JSON",
        description="Render one lumitexel per point. points.json is a list of objects with "
        "position (mm, on the sample plane), normal, tangent, rho_d, rho_s, alpha_x, alpha_y.")
    parser.add_argument("--rig", default="mini", help="built-in rig name or rig file")
    parser.add_argument("--points", required=True, help="points JSON file")
    parser.add_argument("--out", required=True, help="output .npy, float32 (N, c)")
    parser.set_defaults(func=run)


POSITION_MAX_MM = 1e6  # |coordinate| of a point: a kilometre is no sample


def _finite(x: Any) -> float | None:
    """``x`` as a finite float, or None (not a number, a bool, NaN, infinity, a huge integer)."""
    if isinstance(x, bool) or not isinstance(x, int | float):
        return None
    try:
        value = float(x)
    except OverflowError:
        return None
    return value if math.isfinite(value) else None


def _field_problem(key: str, v: Any) -> str | None:
    """Why point field ``key`` = ``v`` is refused, or None when it is valid."""
    from pipeline.maps.svbrdf import ALBEDO_MAX, ALPHA_MIN
    from pipeline.physics.rig import short_repr

    size = FIELDS[key]
    values = [v] if size == 1 else v
    ok = isinstance(values, list) and len(values) == size
    numbers = [_finite(x) for x in values] if ok else []
    if not ok or any(x is None for x in numbers):
        want = f"a list of {size} finite numbers" if size > 1 else "a finite number"
        return f"must be {want}, got {short_repr(v)}"
    low, high, text = {
        "rho_d": (0.0, ALBEDO_MAX, f"in [0, {ALBEDO_MAX:g}]"),
        "rho_s": (0.0, ALBEDO_MAX, f"in [0, {ALBEDO_MAX:g}]"),
        "alpha_x": (ALPHA_MIN, 1.0, f"a GGX alpha in [{ALPHA_MIN:g}, 1]"),
        "alpha_y": (ALPHA_MIN, 1.0, f"a GGX alpha in [{ALPHA_MIN:g}, 1]"),
    }.get(key, (-POSITION_MAX_MM, POSITION_MAX_MM, f"of magnitude at most {POSITION_MAX_MM:g}"))
    if not all(low <= x <= high for x in numbers):  # type: ignore[operator]
        return f"must be {text}, got {short_repr(v)}"
    return None


def read_points(path: Path) -> dict[str, list[Any]]:
    """points.json: a non-empty list of points, every field a finite number in its range."""
    try:
        raw = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise LumistageError(f"{path}: file not found") from None
    except json.JSONDecodeError as exc:
        raise FileFormatError(path, f"line {exc.lineno}", exc.msg) from None
    except (ValueError, RecursionError) as exc:  # e.g. an integer beyond Python's digit limit
        raise FileFormatError(path, "", f"not readable JSON ({str(exc).split(':')[0]})") from None
    if not isinstance(raw, list) or not raw:
        raise FileFormatError(path, "", "must be a non-empty list of point objects")
    cols: dict[str, list[Any]] = {k: [] for k in FIELDS}
    for i, point in enumerate(raw):
        if not isinstance(point, dict):
            raise FileFormatError(path, f"[{i}]", "must be an object")
        for key in FIELDS:
            if key not in point:
                raise FileFormatError(path, f"[{i}].{key}", "is missing")
            problem = _field_problem(key, point[key])
            if problem:
                raise FileFormatError(path, f"[{i}].{key}", problem)
            cols[key].append(point[key])
    return cols


def check_points_memory(path: Path, points: int | None, leds: int) -> None:
    """Refuse a points file whose parsing (``points`` None) or rendering would exceed the memory
    budget (pipeline.memory_budget)."""
    from pipeline.memory_budget import check_memory, format_bytes, json_estimate, lumitexel_estimate
    from pipeline.physics.lumitexel import DEFAULT_CHUNK_ELEMENTS

    if points is None:
        try:
            size = path.stat().st_size
        except OSError:  # reading it says what is wrong
            return
        check_memory(json_estimate(size), f"{path}: reading {format_bytes(size)} of points",
                     "split the points into smaller files")
        return
    check_memory(lumitexel_estimate(points, leds, DEFAULT_CHUNK_ELEMENTS),
                 f"{path}: rendering {points:,} lumitexels of {leds:,} LEDs",
                 "split the points into smaller files")


def run(args: argparse.Namespace) -> int:
    import numpy as np
    import torch

    from app.cli.common import output_path
    from pipeline.physics.lumitexel import RigTensors, render_lumitexels
    from pipeline.physics.rig import load_rig

    rig = load_rig(args.rig)
    path = Path(args.points)
    check_points_memory(path, None, rig.num_leds)  # before parsing the file
    cols = read_points(path)
    check_points_memory(path, len(cols["position"]), rig.num_leds)  # before rendering
    t = {k: torch.tensor(v, dtype=torch.float64) for k, v in cols.items()}
    for i, (nrm, tan) in enumerate(zip(t["normal"], t["tangent"], strict=True)):
        if torch.linalg.vector_norm(nrm) < 1e-9 or nrm[2] <= 0:
            raise FileFormatError(path, f"[{i}].normal", "must be a non-zero vector with z > 0")
        if torch.linalg.vector_norm(torch.linalg.cross(nrm, tan)) < 1e-9:
            raise FileFormatError(path, f"[{i}].tangent", "must not be parallel to the normal")
    m = render_lumitexels(RigTensors.from_rig(rig, dtype=torch.float64), t["position"],
                          t["normal"], t["tangent"], t["rho_d"], t["rho_s"], t["alpha_x"],
                          t["alpha_y"])
    bad = torch.nonzero(~torch.isfinite(m).all(dim=1))
    if len(bad):  # the last guard: e.g. a point placed on an LED (r = 0)
        raise FileFormatError(path, f"[{int(bad[0])}].position", "gives a non-finite lumitexel "
                              "(is the point on an LED?)")
    out = output_path(args.out, (".npy",))
    np.save(out, m.numpy().astype(np.float32))
    print(f"wrote {out} ({m.shape[0]} lumitexels of {m.shape[1]} LEDs)")
    return 0
