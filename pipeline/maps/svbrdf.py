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
import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from pipeline.errors import FileFormatError, LumistageError
from pipeline.exr import read_exr, read_exr_attributes, write_exr
from pipeline.fileio import atomic_write_text, non_finite_field, read_json, short_repr

MAPS_FORMAT = "lumistage-maps"
MAPS_VERSION = 1

# What validation accepts (docs/maps.md, "Validation").
UNIT_TOLERANCE = 0.01  # a normal or tangent may be off unit length by this; load_maps rescales it
PERPENDICULAR_TOLERANCE = 0.01  # |t·n| of the unit vectors; the BRDF frame re-orthogonalises the rest
# Far above any physical albedo (ρd <= 1, ρs <= 1/F0 = 25), yet refusing the absurd values
# that overflow float32 radiance when rendered.
ALBEDO_MAX = 1e6
# GGX α: at most 1 (fully rough); the floor, far below the fitter's 0.005, keeps the GGX
# terms finite in float32 rendering (a zero α is a delta lobe no texel can hold).
ALPHA_MIN = 1e-6
EXTENT_MAX_MM = 1e6  # |x|, |y| of the extent: a kilometre is no sample
MAX_SIDE = 32768  # texels per side: maps.json's size is checked against this before any read
FLAGS_LIMIT = 2**32  # flags are uint32 bit sets
FLOAT_MAX = math.inf  # an upper bound _require narrows to the dtype's largest float: refuses inf
# The file each field is stored in (load_maps names it in errors).
FIELD_FILES = {"normal": "normal.exr", "tangent": "tangent.exr", "alpha_x": "alpha.exr",
               "alpha_y": "alpha.exr", "rho_d": "rho_d.exr", "rho_s": "rho_s.exr",
               "residual": "residual.exr", "flags": "flags.exr", "mask": "mask.exr",
               "extent_mm": "maps.json", "metadata": "maps.json"}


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

    def validate(self, where: str = "maps", files: Mapping[str, str] | None = None) -> None:
        """Check every field's shape, dtype and range (docs/maps.md, "Validation").

        Errors name ``where`` (or the field's file in ``files``, field -> path) and the field.
        The range checks also refuse NaN and infinity.
        """
        def at(name: str) -> str:
            return (files or {}).get(name, where)

        check_extent(self.extent_mm, at("extent_mm"))
        if not isinstance(self.metadata, dict):
            raise FileFormatError(at("metadata"), "metadata", "must be an object")
        bad = non_finite_field(self.metadata, "metadata")
        if bad is not None:  # metadata goes into exports' JSON, where NaN is invalid
            raise FileFormatError(at("metadata"), bad, "must be a finite number, not NaN or infinity")
        normal = np.asarray(self.normal)
        if normal.ndim != 3 or normal.shape[-1] != 3 or 0 in normal.shape:
            raise FileFormatError(at("normal"), "normal", f"has shape {normal.shape}, expected (H, W, 3)")
        h, w = normal.shape[:2]
        for name, shape in (("normal", (h, w, 3)), ("tangent", (h, w, 3)), ("alpha_x", (h, w)),
                            ("alpha_y", (h, w)), ("rho_d", (h, w, 3)), ("rho_s", (h, w, 3))):
            _check_real(getattr(self, name), shape, at(name), name)
        squared = {name: _check_unit(getattr(self, name), at(name), name) for name in ("normal", "tangent")}
        _check_perpendicular(self.tangent, self.normal, squared, at("tangent"))
        for name in ("alpha_x", "alpha_y"):
            _require(getattr(self, name), ALPHA_MIN, 1.0, at(name), name, f"must be in [{ALPHA_MIN:g}, 1]")
        for name in ("rho_d", "rho_s"):
            _require(getattr(self, name), 0.0, ALBEDO_MAX, at(name), name, f"must be in [0, {ALBEDO_MAX:g}]")
        self._validate_optional(at, (h, w))

    def _validate_optional(self, at: Callable[[str], str], shape: tuple[int, int]) -> None:
        if self.residual is not None:
            _check_real(self.residual, shape, at("residual"), "residual")
            _require(self.residual, 0.0, FLOAT_MAX, at("residual"), "residual", "must be finite and >= 0")
        if self.flags is not None:
            flags = np.asarray(self.flags)
            if flags.dtype.kind not in "iu" or flags.shape != shape:
                raise FileFormatError(at("flags"), "flags", f"must be integers of shape {shape}, got "
                                      f"{flags.dtype} {flags.shape}")
            _require(flags, 0, FLAGS_LIMIT - 1, at("flags"), "flags", "must be uint32 bit sets")
        if self.mask is not None:
            mask = np.asarray(self.mask)
            if mask.dtype != np.bool_ or mask.shape != shape:
                raise FileFormatError(at("mask"), "mask", f"must be booleans of shape {shape}, got "
                                      f"{mask.dtype} {mask.shape}")


def check_extent(extent: Any, where: str) -> tuple[float, float, float, float]:
    """``extent_mm`` as four floats: finite, within EXTENT_MAX_MM, x0 < x1 and y0 < y1."""
    ok = isinstance(extent, list | tuple) and len(extent) == 4
    values = [_finite_float(v) for v in extent] if ok else []
    if not ok or any(v is None or abs(v) > EXTENT_MAX_MM for v in values):
        raise FileFormatError(where, "extent_mm", f"must be [x0, y0, x1, y1], four finite numbers of "
                              f"magnitude at most {EXTENT_MAX_MM:g} mm, got {short_repr(extent)}")
    x0, y0, x1, y1 = values  # type: ignore[misc]
    if not (x0 < x1 and y0 < y1):
        raise FileFormatError(where, "extent_mm", f"must have x0 < x1 and y0 < y1, got {list(values)}")
    return x0, y0, x1, y1  # type: ignore[return-value]


def _finite_float(value: Any) -> float | None:
    """``value`` as a finite float, or None (NaN, infinity, a bool, a huge integer, not a number)."""
    if isinstance(value, bool) or not isinstance(value, int | float | np.integer | np.floating):
        return None
    try:
        x = float(value)
    except OverflowError:
        return None
    return x if math.isfinite(x) else None


def _check_real(arr: Any, shape: tuple[int, ...], where: str, name: str) -> None:
    a = np.asarray(arr)
    if a.shape != shape:
        raise FileFormatError(where, name, f"has shape {a.shape}, expected {shape}")
    if a.dtype.kind not in "fiu":
        raise FileFormatError(where, name, f"must hold real numbers, got {a.dtype}")


def _require(values: Any, low: float, high: float, where: str, name: str, problem: str,
             arr: Any = None) -> None:
    """Refuse the texels where ``values`` is outside [low, high] or NaN; ``arr`` (default the
    values) is what the message shows. The common case, all valid, costs two reductions."""
    values = np.asarray(values)
    if values.dtype.kind == "f":  # a bound beyond the dtype's range would overflow when cast to it
        high = min(high, float(np.finfo(values.dtype).max))
    if np.min(values) >= low and np.max(values) <= high:  # NaN fails both comparisons
        return
    bad = ~((values >= low) & (values <= high))
    _refuse_texels(values if arr is None else arr, bad, where, name, problem)


def _refuse_texels(arr: Any, bad: np.ndarray, where: str, name: str, problem: str) -> None:
    """Raise naming how many texels are ``bad`` (per texel, or per channel) and the first one."""
    bad = np.asarray(bad)
    if not bad.any():
        return
    per_texel = bad.reshape(*bad.shape[:2], -1).any(axis=-1)
    r, c = np.unravel_index(int(np.argmax(per_texel)), per_texel.shape)
    value = np.asarray(arr)[r, c].reshape(-1)
    shown = ", ".join(f"{v:.6g}" for v in value.tolist())
    shown = f"[{shown}]" if value.size > 1 else shown
    raise FileFormatError(where, name, f"{problem}: {int(per_texel.sum())} texel(s), the first at row {r}, "
                          f"column {c} holds {shown}")


def _dot(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    # by components: a sum over a last axis of 3 is many times slower on big maps
    return a[..., 0] * b[..., 0] + a[..., 1] * b[..., 1] + a[..., 2] * b[..., 2]


def _check_unit(v: Any, where: str, name: str) -> np.ndarray:
    """Refuse vectors off unit length by more than UNIT_TOLERANCE (NaN included); returns the
    squared lengths."""
    v = np.asarray(v)
    # A component beyond ±2 (or NaN) is refused anyway; clipping it to 2 keeps the squares
    # from overflowing. NaN fails the comparison, so the common case costs two reductions.
    within = max(np.max(v), -np.min(v)) <= 2
    safe = v if within else np.clip(np.nan_to_num(v, nan=3.0), -2, 2)
    squared = _dot(safe, safe)
    _require(squared, (1 - UNIT_TOLERANCE) ** 2, (1 + UNIT_TOLERANCE) ** 2, where, name,
             f"must be unit vectors (length within {UNIT_TOLERANCE:g} of 1)", arr=v)
    return squared


def _check_perpendicular(tangent: Any, normal: Any, squared: dict[str, np.ndarray], where: str) -> None:
    t, n = np.asarray(tangent), np.asarray(normal)
    cos = np.abs(_dot(t, n)) / np.sqrt(squared["tangent"] * squared["normal"])
    _require(cos, 0.0, PERPENDICULAR_TOLERANCE, where, "tangent",
             f"must be perpendicular to the normal (|cos| <= {PERPENDICULAR_TOLERANCE:g})", arr=tangent)


def _unit_length(v: np.ndarray) -> np.ndarray:
    """``v`` (already validated) with texels off unit length by more than rounding scaled to 1."""
    length = np.sqrt(_dot(v, v))[..., None]
    off = np.abs(length - 1) > 1e-6
    return np.where(off, v / length, v).astype(v.dtype) if off.any() else v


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


def _read_size(doc: dict[str, Any], path: Path) -> tuple[int, int]:
    """maps.json's ``size`` [W, H] as (H, W), checked before any image is read."""
    size = doc.get("size")
    ok = (isinstance(size, list) and len(size) == 2
          and all(isinstance(v, int) and not isinstance(v, bool) and 1 <= v <= MAX_SIDE for v in size))
    if not ok:
        raise FileFormatError(path, "size", f"must be [W, H], two integers in 1..{MAX_SIDE}, "
                              f"got {short_repr(size)}")
    return size[1], size[0]


def _listed_files(doc: dict[str, Any], path: Path) -> set[str] | None:
    """maps.json's ``files`` (the EXRs save_maps wrote), or None for a folder without the list."""
    if "files" not in doc:
        return None
    files = doc["files"]
    if not isinstance(files, list) or not all(isinstance(f, str) for f in files):
        raise FileFormatError(path, "files", "must be a list of file names")
    return set(files)


def _read_map(folder: Path, name: str, shape: tuple[int, ...], listed: set[str] | None,
              required: bool = True) -> np.ndarray | None:
    """One EXR whose size and channels match ``shape`` (the header is checked before the pixels)."""
    p = folder / f"{name}.exr"
    # An optional map that maps.json does not list is a leftover of an earlier save: ignored.
    if not required and listed is not None and p.name not in listed:
        return None
    if not p.exists():
        if required or listed is not None:
            raise LumistageError(f"{p}: map missing from the maps folder")
        return None
    window = read_exr_attributes(p).get("dataWindow")
    try:
        (x0, y0), (x1, y1) = window  # type: ignore[misc]
        width, height = int(x1) - int(x0) + 1, int(y1) - int(y0) + 1
    except (TypeError, ValueError):
        raise FileFormatError(p, "dataWindow", "is missing or malformed") from None
    if (height, width) != shape[:2]:
        raise FileFormatError(p, "size", f"is {width} x {height} texels, maps.json size says "
                              f"{shape[1]} x {shape[0]}")
    arr = read_exr(p)
    got = arr.shape[2] if arr.ndim == 3 else 1
    want = shape[2] if len(shape) == 3 else 1
    if got != want and not (name == "alpha" and got == 2):
        raise FileFormatError(p, "channels", f"has {got} channel(s), expected {want}")
    return arr


def _flags_from_exr(values: np.ndarray, path: Path) -> np.ndarray:
    _require(values, 0, FLAGS_LIMIT - 1, str(path), "flags", "must be integers in 0..2^32-1")
    _refuse_texels(values, values != np.round(values), str(path), "flags", "must be integers in 0..2^32-1")
    return values.astype(np.uint32)


def _mask_from_exr(values: np.ndarray, path: Path) -> np.ndarray:
    _refuse_texels(values, (values != 0) & (values != 1), str(path), "mask", "must be 0 or 1")
    return values > 0.5


def load_maps(folder: str | Path) -> SvbrdfMaps:
    """Read a maps folder written by ``save_maps``; a bad folder names the file and field.

    Every field is validated (``SvbrdfMaps.validate``); normals and tangents within
    UNIT_TOLERANCE of unit length are rescaled to unit length.
    """
    folder = Path(folder)
    meta_path = folder / "maps.json"
    doc = read_json(meta_path, MAPS_FORMAT, MAPS_VERSION,
                    missing=f"{folder}: not a Lumistage maps folder (no maps.json)")
    h, w = _read_size(doc, meta_path)
    extent = check_extent(doc.get("extent_mm"), str(meta_path))
    bad = non_finite_field(doc)
    if bad is not None:
        raise FileFormatError(meta_path, bad, "must be a finite number, not NaN or infinity")
    listed = _listed_files(doc, meta_path)

    def img(name: str, channels: int = 0, required: bool = True) -> np.ndarray | None:
        shape = (h, w, channels) if channels else (h, w)
        return _read_map(folder, name, shape, listed, required)

    alpha = img("alpha", 3)
    assert alpha is not None
    residual = img("residual", required=False)
    flags = img("flags", required=False)
    mask = img("mask", required=False)
    maps = SvbrdfMaps(
        normal=img("normal", 3),  # type: ignore[arg-type]
        tangent=img("tangent", 3),  # type: ignore[arg-type]
        alpha_x=alpha[..., 0],
        alpha_y=alpha[..., 1],
        rho_d=img("rho_d", 3),  # type: ignore[arg-type]
        rho_s=img("rho_s", 3),  # type: ignore[arg-type]
        extent_mm=extent,
        residual=residual,
        flags=None if flags is None else _flags_from_exr(flags, folder / "flags.exr"),
        mask=None if mask is None else _mask_from_exr(mask, folder / "mask.exr"),
        metadata=doc.get("metadata", {}),
    )
    maps.validate(str(folder), {k: str(folder / f) for k, f in FIELD_FILES.items()})
    maps.normal = _unit_length(maps.normal)
    maps.tangent = _unit_length(maps.tangent)
    return maps
