"""SVBRDF texture maps: the in-memory type and the on-disk folder format.

A maps folder (format ``lumistage-maps`` version 1, see docs/maps.md) holds float32
OpenEXR files and sRGB PNG previews:

    maps.json     format, version, size, extent_mm, conventions, provenance
    normal.exr    RGB = world normal (x, y, z), unit, z > 0
    tangent.exr   RGB = world tangent (x, y, z), unit, ⟂ normal
    alpha.exr     R = αx (along the tangent), G = αy (along b = n × t), B = 0; GGX α, not squared
    rho_d.exr     RGB diffuse albedo, linear
    rho_s.exr     RGB specular albedo, linear (multiplies D F G / 4 cos cos with F0 = 0.04)
    residual.exr  Y = final fitting residual (optional)
    flags.exr     Y = fitting flags as integers (optional; see pipeline.fit flags)

Texel (row r, column c) covers the sample plane at x = x0 + (c + 0.5) (x1 - x0) / W,
y = y1 - (r + 0.5) (y1 - y0) / H: the image is the sample seen from above, image up is
+y (towards the back board). Normals are therefore in the OpenGL (+Y up) convention.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from pipeline.errors import FileFormatError, LumistageError
from pipeline.exr import read_exr, write_exr
from pipeline.fileio import atomic_write_text, read_json

MAPS_FORMAT = "lumistage-maps"
MAPS_VERSION = 1


def texel_centres(shape: tuple[int, int], extent_mm: tuple[float, float, float, float]) -> np.ndarray:
    """(H, W, 3) centres on the sample plane (mm) of a texel grid in the maps' orientation."""
    h, w = shape
    x0, y0, x1, y1 = extent_mm
    xs = x0 + (np.arange(w) + 0.5) * (x1 - x0) / w
    ys = y1 - (np.arange(h) + 0.5) * (y1 - y0) / h
    gx, gy = np.meshgrid(xs, ys)
    return np.stack([gx, gy, np.zeros_like(gx)], axis=-1)


@dataclass
class SvbrdfMaps:
    normal: np.ndarray  # (H, W, 3)
    tangent: np.ndarray  # (H, W, 3)
    alpha_x: np.ndarray  # (H, W)
    alpha_y: np.ndarray  # (H, W)
    rho_d: np.ndarray  # (H, W, 3)
    rho_s: np.ndarray  # (H, W, 3)
    extent_mm: tuple[float, float, float, float]  # x0, y0, x1, y1 on the sample plane
    residual: np.ndarray | None = None  # (H, W)
    flags: np.ndarray | None = None  # (H, W) uint32
    mask: np.ndarray | None = None  # (H, W) bool: texels that hold a measured point
    metadata: dict[str, Any] = field(default_factory=dict)

    @property
    def shape(self) -> tuple[int, int]:
        return int(self.normal.shape[0]), int(self.normal.shape[1])

    def positions(self) -> np.ndarray:
        """(H, W, 3) texel centres on the sample plane, mm."""
        return texel_centres(self.shape, self.extent_mm)

    def flat(self) -> dict[str, np.ndarray]:
        """Per-texel arrays flattened to (H*W, ...), for the renderers and the fitter."""
        return {
            "position": self.positions().reshape(-1, 3),
            "normal": self.normal.reshape(-1, 3),
            "tangent": self.tangent.reshape(-1, 3),
            "alpha_x": self.alpha_x.reshape(-1),
            "alpha_y": self.alpha_y.reshape(-1),
            "rho_d": self.rho_d.reshape(-1, 3),
            "rho_s": self.rho_s.reshape(-1, 3),
        }

    def validate(self, where: str = "maps") -> None:
        h, w = self.shape
        expect = {"normal": (h, w, 3), "tangent": (h, w, 3), "alpha_x": (h, w),
                  "alpha_y": (h, w), "rho_d": (h, w, 3), "rho_s": (h, w, 3)}
        for name, shape in expect.items():
            arr = getattr(self, name)
            if arr.shape != shape:
                raise FileFormatError(where, name, f"has shape {arr.shape}, expected {shape}")
            if not np.all(np.isfinite(arr)):
                raise FileFormatError(where, name, "contains NaN or infinite values")


def _preview_srgb(linear: np.ndarray) -> np.ndarray:
    x = np.clip(linear, 0.0, 1.0)
    srgb = np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.power(x, 1 / 2.4) - 0.055)
    return np.round(srgb * 255).astype(np.uint8)


def _preview_direct(values01: np.ndarray) -> np.ndarray:
    return np.round(np.clip(values01, 0.0, 1.0) * 255).astype(np.uint8)


def preview_images(maps: SvbrdfMaps) -> dict[str, np.ndarray]:
    """uint8 RGB previews as in Fig. 13: vectors by (v + 1) / 2, αx/αy in red/green."""
    alpha = np.stack([maps.alpha_x, maps.alpha_y, np.zeros_like(maps.alpha_x)], axis=-1)
    return {
        "normal": _preview_direct((maps.normal + 1) / 2),
        "tangent": _preview_direct((maps.tangent + 1) / 2),
        # roughness 0.5 (the top of the training range) maps to full intensity
        "alpha": _preview_direct(alpha / 0.5),
        "rho_d": _preview_srgb(maps.rho_d),
        "rho_s": _preview_srgb(maps.rho_s),
    }


def save_maps(maps: SvbrdfMaps, folder: str | Path, previews: bool = True) -> Path:
    """Write the maps folder (EXR, then PNG previews, then maps.json last)."""
    from pipeline.physics.layout_image import write_png

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    maps.validate(str(folder))
    alpha = np.stack([maps.alpha_x, maps.alpha_y, np.zeros_like(maps.alpha_x)], axis=-1)
    files = {"normal": maps.normal, "tangent": maps.tangent, "alpha": alpha,
             "rho_d": maps.rho_d, "rho_s": maps.rho_s}
    if maps.residual is not None:
        files["residual"] = maps.residual
    if maps.flags is not None:
        files["flags"] = maps.flags.astype(np.float32)
    if maps.mask is not None:
        files["mask"] = maps.mask.astype(np.float32)
    for name, arr in files.items():
        write_exr(folder / f"{name}.exr", arr)
    if previews:
        for name, img in preview_images(maps).items():
            write_png(folder / f"{name}.png", img)
    h, w = maps.shape
    doc = {
        "format": MAPS_FORMAT,
        "version": MAPS_VERSION,
        "size": [w, h],
        "extent_mm": list(maps.extent_mm),
        "files": sorted(f"{n}.exr" for n in files),
        "conventions": {
            "space": "world frame of the sample plane: x right, y towards the back, z up",
            "image_orientation": "row 0 is the back edge (max y), column 0 the left edge (min x)",
            "normal": "unit world vector, z > 0; image up = +y, so OpenGL (+Y) normal maps",
            "alpha": "GGX roughness alpha (not squared): R = along tangent, G = along n x t",
            "albedo": "linear, not sRGB; PNG previews are sRGB encoded",
            "brdf": "rho_d/pi + rho_s D F G / (4 cos_i cos_o), Schlick F0 = 0.04",
        },
        "metadata": maps.metadata,
    }
    atomic_write_text(folder / "maps.json", json.dumps(doc, indent=2) + "\n")
    return folder


def load_maps(folder: str | Path) -> SvbrdfMaps:
    """Read a maps folder written by ``save_maps``; a bad folder names the file and field."""
    folder = Path(folder)
    meta_path = folder / "maps.json"
    doc = read_json(meta_path, MAPS_FORMAT, MAPS_VERSION,
                    missing=f"{folder}: not a Lumistage maps folder (no maps.json)")
    extent = doc.get("extent_mm")
    if not (isinstance(extent, list) and len(extent) == 4):
        raise FileFormatError(meta_path, "extent_mm", "must be [x0, y0, x1, y1]")

    def img(name: str, required: bool = True) -> np.ndarray | None:
        p = folder / f"{name}.exr"
        if not p.exists():
            if required:
                raise LumistageError(f"{p}: map missing from the maps folder")
            return None
        return read_exr(p)

    alpha = img("alpha")
    assert alpha is not None
    residual = img("residual", False)
    flags = img("flags", False)
    mask = img("mask", False)
    maps = SvbrdfMaps(
        normal=img("normal"),  # type: ignore[arg-type]
        tangent=img("tangent"),  # type: ignore[arg-type]
        alpha_x=alpha[..., 0],
        alpha_y=alpha[..., 1],
        rho_d=img("rho_d"),  # type: ignore[arg-type]
        rho_s=img("rho_s"),  # type: ignore[arg-type]
        extent_mm=tuple(float(v) for v in extent),  # type: ignore[arg-type]
        residual=residual,
        flags=None if flags is None else flags.astype(np.uint32),
        mask=None if mask is None else mask > 0.5,
        metadata=doc.get("metadata", {}),
    )
    maps.validate(str(folder))
    return maps
