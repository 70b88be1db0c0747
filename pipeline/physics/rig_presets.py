"""The built-in rigs, generated from a few numbers so their choices stay explicit.

``python -m pipeline.physics.rig_presets`` rewrites ``resources/rigs/*.json``; a test checks
the shipped files equal what this module generates. The choices are documented in
docs/rigs.md.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np

from pipeline.physics.rig import RIG_FORMAT, RIG_VERSION, save_rig_dict
from pipeline.resources import resource_path

BOX = (420.0, 360.0, 210.0)  # x (left-right), y (front-back), z (height), mm
FULL_PITCH = 6.0  # mm, the full rig's LED spacing on every board
BOARD_Z_CENTRE = BOX[2] / 2
CAMERA_POSITION = (0.0, -200.0, 200.0)  # 45 degrees above the front, 283 mm from the centre

# name, columns, rows of the full rig (Fig. 4 layout that fits the box and sums to 10,240)
FULL_BOARDS = (("left", 48, 32), ("right", 48, 32), ("front", 64, 32), ("back", 64, 32),
               ("top", 64, 48))


def _board_frame(name: str) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(centre, column_axis, row_axis, normal) of a board on the box wall ``name``."""
    hx, hy, hz = BOX[0] / 2, BOX[1] / 2, BOX[2]
    z = BOARD_Z_CENTRE
    ex, ey, ez = np.eye(3)
    return {
        "left": (np.array([-hx, 0, z]), ey, ez, ex),
        "right": (np.array([hx, 0, z]), ey, ez, -ex),
        "front": (np.array([0, -hy, z]), ex, ez, ey),
        "back": (np.array([0, hy, z]), ex, ez, -ey),
        "top": (np.array([0, 0, hz]), ex, ey, -ez),
    }[name]


def unfold(name: str, point: np.ndarray) -> np.ndarray:
    """Unfolded-net coordinates (mm) of a point on wall ``name``, seen from above.

    The top board keeps (x, y); each side wall is hinged at its top edge and
    folded outwards, so the net is a cross with the top in the middle.
    """
    x, y, z = point
    hx, hy, hz = BOX[0] / 2, BOX[1] / 2, BOX[2]
    drop = hz - z
    return {
        "top": np.array([x, y]),
        "front": np.array([x, -hy - drop]),
        "back": np.array([x, hy + drop]),
        "left": np.array([-hx - drop, y]),
        "right": np.array([hx + drop, y]),
    }[name]


def _board(name: str, columns: int, rows: int, pitch: float, origin: np.ndarray) -> dict[str, Any]:
    _, col_axis, row_axis, normal = _board_frame(name)
    lay_origin = unfold(name, origin)
    lay_col = unfold(name, origin + col_axis) - lay_origin
    lay_row = unfold(name, origin + row_axis) - lay_origin
    return {
        "name": name,
        "origin": [round(float(v), 6) for v in origin],
        "column_axis": col_axis.tolist(),
        "row_axis": row_axis.tolist(),
        "normal": normal.tolist(),
        "columns": columns,
        "rows": rows,
        "pitch": [pitch, pitch],
        "led_size": [1.4, 1.4],
        "power": 1.0,
        "profile": {"type": "uniform"},
        "layout": {
            "origin": [round(float(v), 6) for v in lay_origin],
            "column_axis": lay_col.tolist(),
            "row_axis": lay_row.tolist(),
        },
    }


def _centred_origin(name: str, columns: int, rows: int, pitch: float) -> np.ndarray:
    centre, col_axis, row_axis, _ = _board_frame(name)
    return centre - (columns - 1) * pitch / 2 * col_axis - (rows - 1) * pitch / 2 * row_axis


def _camera(width: int, height: int) -> dict[str, Any]:
    # Focal length so that a 150 mm wide field spans the image width at the sample centre.
    distance = float(np.linalg.norm(CAMERA_POSITION))
    f = round(width * distance / 150.0, 3)
    return {
        "position": list(CAMERA_POSITION),
        "look_at": [0.0, 0.0, 0.0],
        "up": [0.0, 0.0, 1.0],
        "intrinsics": {"width": width, "height": height, "fx": f, "fy": f,
                       "cx": (width - 1) / 2, "cy": (height - 1) / 2},
    }


def brightest_led_gain(positions: np.ndarray, normals: np.ndarray) -> float:
    """max over LEDs of cos θ_p · cos θ_l / r² for a point at the origin with normal +z."""
    r2 = np.sum(positions**2, axis=1)
    r = np.sqrt(r2)
    cos_p = positions[:, 2] / r
    cos_l = np.maximum(0.0, -np.sum(normals * positions, axis=1) / r)
    return float(np.max(cos_p * cos_l / r2))


def _set_power(doc: dict[str, Any], power: float) -> None:
    for board in doc["boards"]:
        board["power"] = power
    doc["power_normalization"] = (
        "E_l is chosen so that a white Lambertian point (rho_d = 1) at the centre of the "
        "sample plane, normal +z, lit by its brightest LED alone gives lumitexel value 1"
    )


def _normalising_power(doc: dict[str, Any]) -> float:
    from pipeline.physics.rig import rig_from_dict

    rig = rig_from_dict(doc)
    # m = E * (rho_d / pi) * cos_p * cos_l / r^2 with rho_d = 1 must peak at 1.
    return round(math.pi / brightest_led_gain(rig.positions, rig.normals), 3)


def _document(name: str, description: str, boards: list[dict[str, Any]],
              camera: dict[str, Any]) -> dict[str, Any]:
    return {
        "format": RIG_FORMAT,
        "version": RIG_VERSION,
        "name": name,
        "description": description,
        "units": "mm",
        "box_size": list(BOX),
        "boards": boards,
        "camera": camera,
        "sample_region": {"center": [0.0, 0.0], "size": [120.0, 120.0]},
    }


def kang2018() -> dict[str, Any]:
    boards = [_board(n, c, r, FULL_PITCH, _centred_origin(n, c, r, FULL_PITCH))
              for n, c, r in FULL_BOARDS]
    doc = _document("kang2018", "The paper's lightstage: 10,240 LEDs on 5 boards, pitch 6 mm.",
                    boards, _camera(2736, 2192))
    _set_power(doc, _normalising_power(doc))
    return doc


def kang2018_gt() -> dict[str, Any]:
    """Every other LED of kang2018 in both directions: the same physical LEDs and power."""
    full = kang2018()
    boards = []
    for b in full["boards"]:
        sub = _board(b["name"], b["columns"] // 2, b["rows"] // 2, 2 * FULL_PITCH,
                     np.array(b["origin"]))
        sub["power"] = b["power"]
        boards.append(sub)
    doc = _document("kang2018-gt", "Uniform quarter of kang2018 (2,560 LEDs: even rows and "
                    "columns of every board) for one-light-at-a-time ground truth.",
                    boards, full["camera"])
    doc["subsample_of"] = {"rig": "kang2018", "stride": 2}
    doc["power_normalization"] = full["power_normalization"] + " (of the full rig kang2018)"
    return doc


def mini() -> dict[str, Any]:
    pitch = 4 * FULL_PITCH
    boards = [_board(n, c // 4, r // 4, pitch, _centred_origin(n, c // 4, r // 4, pitch))
              for n, c, r in FULL_BOARDS]
    doc = _document("mini", "The kang2018 box with a quarter of the LEDs per axis (640 LEDs, "
                    "pitch 24 mm): the default for CPU work, tests and the demo.",
                    boards, _camera(256, 205))
    _set_power(doc, _normalising_power(doc))
    return doc


PRESETS = {"kang2018": kang2018, "kang2018-gt": kang2018_gt, "mini": mini}


def write_presets(folder: Path | None = None) -> list[Path]:
    folder = folder or resource_path("rigs")
    folder.mkdir(parents=True, exist_ok=True)
    written = []
    for name, make in PRESETS.items():
        path = folder / f"{name}.json"
        save_rig_dict(make(), path)
        written.append(path)
    return written


if __name__ == "__main__":
    for p in write_presets():
        print(p)
