"""``lumistage lumitexel``: render lumitexels for given points and BRDFs."""

from __future__ import annotations

import argparse
import json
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


def read_points(path: Path) -> dict[str, list[Any]]:
    try:
        raw = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise LumistageError(f"{path}: file not found") from None
    except json.JSONDecodeError as exc:
        raise FileFormatError(path, f"line {exc.lineno}", exc.msg) from None
    if not isinstance(raw, list) or not raw:
        raise FileFormatError(path, "", "must be a non-empty list of point objects")
    cols: dict[str, list[Any]] = {k: [] for k in FIELDS}
    for i, point in enumerate(raw):
        if not isinstance(point, dict):
            raise FileFormatError(path, f"[{i}]", "must be an object")
        for key, size in FIELDS.items():
            if key not in point:
                raise FileFormatError(path, f"[{i}].{key}", "is missing")
            v = point[key]
            ok = (isinstance(v, list) and len(v) == size and all(
                isinstance(x, int | float) and not isinstance(x, bool) for x in v)) if size > 1 \
                else isinstance(v, int | float) and not isinstance(v, bool)
            if not ok:
                want = f"a list of {size} numbers" if size > 1 else "a number"
                raise FileFormatError(path, f"[{i}].{key}", f"must be {want}, got {v!r}")
            cols[key].append(v)
    return cols


def run(args: argparse.Namespace) -> int:
    import numpy as np
    import torch

    from app.cli.common import output_path
    from pipeline.physics.lumitexel import RigTensors, render_lumitexels
    from pipeline.physics.rig import load_rig

    rig = load_rig(args.rig)
    path = Path(args.points)
    cols = read_points(path)
    t = {k: torch.tensor(v, dtype=torch.float64) for k, v in cols.items()}
    for i, (nrm, tan) in enumerate(zip(t["normal"], t["tangent"], strict=True)):
        if torch.linalg.vector_norm(nrm) < 1e-9 or nrm[2] <= 0:
            raise FileFormatError(path, f"[{i}].normal", "must be a non-zero vector with z > 0")
        if torch.linalg.vector_norm(torch.linalg.cross(nrm, tan)) < 1e-9:
            raise FileFormatError(path, f"[{i}].tangent", "must not be parallel to the normal")
    for key in ("alpha_x", "alpha_y"):
        bad = torch.nonzero(t[key] <= 0)
        if len(bad):
            raise FileFormatError(path, f"[{int(bad[0])}].{key}", "must be positive")
    m = render_lumitexels(RigTensors.from_rig(rig, dtype=torch.float64), t["position"],
                          t["normal"], t["tangent"], t["rho_d"], t["rho_s"], t["alpha_x"],
                          t["alpha_y"])
    out = output_path(args.out, (".npy",))
    np.save(out, m.numpy().astype(np.float32))
    print(f"wrote {out} ({m.shape[0]} lumitexels of {m.shape[1]} LEDs)")
    return 0
