"""The plain texture set: every map as OpenEXR (exact, linear) and PNG, with a JSON that says
what each file means (format ``lumistage-texture-set`` version 1, docs/export.md).

    textures.json         format, version, size, extent_mm, conventions, one entry per map
    base_color.exr|png    ρd (diffuse albedo); EXR linear, PNG sRGB-encoded
    specular_color.exr|png ρs (specular albedo, Schlick F0 = 0.04 · ρs); EXR linear, PNG sRGB
    normal.exr|png        unit normal in tangent space = world (flat sample); PNG (n + 1) / 2,
                          OpenGL convention (+Y = image up)
    tangent.exr|png       unit tangent (direction of αx), same space and encoding as the normal
    alpha.exr             R = αx, G = αy: GGX α, not squared
    roughness.exr|png     R = sqrt(αx), G = sqrt(αy): "perceptual" roughness, α = roughness²
    mask.exr|png          1 where a texel holds a measurement (only when the maps have a mask)

PNGs hold linear data except the two colours (sRGB). The set is written into a new folder
beside ``FOLDER`` (the JSON last) and swapped in whole, so a folder with a textures.json is
complete and never mixes two exports; files of the folder that are not the set's (a user's
notes) are carried over.
"""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path
from typing import Any

import numpy as np

from pipeline.errors import FileFormatError, LumistageError
from pipeline.export.conventions import linear_to_srgb, srgb_to_linear
from pipeline.export.images import read_png, write_bytes_atomic, write_png
from pipeline.exr import read_exr, write_exr
from pipeline.fileio import fresh_staging, replace_folder, staging_path, write_errors_named
from pipeline.maps.svbrdf import SvbrdfMaps

TEXTURE_SET_FORMAT = "lumistage-texture-set"
TEXTURE_SET_VERSION = 1
MANIFEST = "textures.json"
SET_STEMS = ("base_color", "specular_color", "normal", "tangent", "alpha", "roughness", "mask")

CONVENTIONS = {
    "orientation": "the sample seen from above: row 0 of every file is the back edge (max y), "
                   "column 0 the left edge (min x); image right = +x, image up = +y",
    "uv": "map u to +x and image-up to +y: glTF (v down the image) and MaterialX/OpenGL (v up "
          "the image) loaders both read these files the right way up",
    "tangent_space": "T = +x, B = +y, N = +z of the sample plane; since the sample is flat the "
                     "tangent-space and world-space normals are the same vector",
    "normal_map": "OpenGL convention (+Y up, 'Y+' / green up); DirectX tools must invert green",
    "roughness": "GGX alpha = roughness^2 (glTF, Disney, MaterialX convention); alpha.exr holds "
                 "alpha itself",
    "colour": "EXR files are linear Rec.709/sRGB primaries; base_color.png and specular_color.png "
              "are sRGB-encoded; every other PNG is linear data",
    "brdf": "f = rho_d/pi + rho_s D F G / (4 cos_i cos_o): anisotropic GGX D, separable Smith G, "
            "Schlick F with F0 = 0.04 (rho_s scales the whole lobe)",
    "units": "extent_mm is the sample's size on the plane in millimetres",
}


def _entries(specular_scale: float) -> dict[str, dict[str, Any]]:
    return {
        "base_color": {"meaning": "diffuse albedo rho_d", "channels": "RGB",
                       "exr": {"file": "base_color.exr", "colour_space": "linear"},
                       "png": {"file": "base_color.png", "colour_space": "sRGB", "scale": 1.0}},
        "specular_color": {"meaning": "specular albedo rho_s (F0 = 0.04 rho_s)", "channels": "RGB",
                           "exr": {"file": "specular_color.exr", "colour_space": "linear"},
                           "png": {"file": "specular_color.png", "colour_space": "sRGB",
                                   "scale": specular_scale,
                                   "note": "rho_s = scale * sRGB-decoded value"}},
        "normal": {"meaning": "unit surface normal", "channels": "XYZ",
                   "exr": {"file": "normal.exr", "colour_space": "raw",
                           "encoding": "the vector itself"},
                   "png": {"file": "normal.png", "colour_space": "linear",
                           "encoding": "(v + 1) / 2", "convention": "OpenGL (+Y up)"}},
        "tangent": {"meaning": "unit tangent: the direction of alpha_x", "channels": "XYZ",
                    "exr": {"file": "tangent.exr", "colour_space": "raw",
                            "encoding": "the vector itself"},
                    "png": {"file": "tangent.png", "colour_space": "linear",
                            "encoding": "(v + 1) / 2"}},
        "alpha": {"meaning": "GGX alpha along the tangent (R) and along n x t (G); B = 0",
                  "channels": "RG", "exr": {"file": "alpha.exr", "colour_space": "raw"}},
        "roughness": {"meaning": "sqrt(alpha) along the tangent (R) and along n x t (G); B = 0",
                      "channels": "RG",
                      "exr": {"file": "roughness.exr", "colour_space": "raw"},
                      "png": {"file": "roughness.png", "colour_space": "linear", "scale": 1.0}},
    }


def carried_over(name: str) -> bool:
    """Whether an entry of a texture-set folder is not the set's (a new export keeps it)."""
    p = Path(name)
    return not (name.startswith(".") or name == MANIFEST
                or (p.suffix in (".exr", ".png") and p.stem in SET_STEMS))


def _check_folder(folder: Path) -> None:
    """A folder to replace must be a texture set (or one whose export was interrupted)."""
    if folder.is_dir() and not (folder / MANIFEST).exists():
        foreign = sorted(n for n in os.listdir(folder) if carried_over(n))
        if foreign:
            raise LumistageError(f"{folder}: is not a texture set (it holds {foreign[0]!r} and no "
                                 f"{MANIFEST}); give --out a new or empty folder")


def export_texture_set(maps: SvbrdfMaps, folder: str | Path, png_bits: int = 16) -> Path:
    """Write the texture set as ``folder`` (a new folder swapped in for an old set); returns the
    manifest path."""
    maps.validate()
    folder = Path(folder)
    if folder.exists() and not folder.is_dir():
        raise LumistageError(f"{folder}: exists and is a file; a texture set is written into a folder")
    _check_folder(folder)
    staged = staging_path(folder)
    try:
        with write_errors_named(folder, {staged: folder}):
            fresh_staging(folder)
            _write_set(maps, staged, png_bits)
            replace_folder(staged, folder, carried_over)
    except BaseException:
        shutil.rmtree(staged, ignore_errors=True)  # frees the space a full disk needs
        raise
    return folder / MANIFEST


def _write_set(maps: SvbrdfMaps, folder: Path, png_bits: int) -> None:
    zeros = np.zeros_like(maps.alpha_x)
    alpha = np.stack([maps.alpha_x, maps.alpha_y, zeros], axis=-1)
    rough = np.sqrt(np.clip(alpha, 0.0, None))
    spec_scale = float(max(1.0, np.max(maps.rho_s)))
    exrs = {"base_color": maps.rho_d, "specular_color": maps.rho_s, "normal": maps.normal,
            "tangent": maps.tangent, "alpha": alpha, "roughness": rough}
    entries = _entries(spec_scale)
    if maps.mask is not None:
        exrs["mask"] = maps.mask.astype(np.float32)
        entries["mask"] = {"meaning": "1 where the texel holds a measured point, 0 elsewhere",
                           "channels": "Y", "exr": {"file": "mask.exr", "colour_space": "raw"},
                           "png": {"file": "mask.png", "colour_space": "linear"}}
    for name, arr in exrs.items():
        write_exr(folder / f"{name}.exr", arr)
    pngs = {"base_color": linear_to_srgb(maps.rho_d),
            "specular_color": linear_to_srgb(maps.rho_s / spec_scale),
            "normal": (maps.normal + 1) / 2, "tangent": (maps.tangent + 1) / 2,
            "roughness": np.clip(rough, 0.0, 1.0)}
    if maps.mask is not None:
        pngs["mask"] = maps.mask.astype(np.float64)
    for name, arr in pngs.items():
        write_png(folder / f"{name}.png", arr, png_bits)
    h, w = maps.shape
    doc = {"format": TEXTURE_SET_FORMAT, "version": TEXTURE_SET_VERSION, "size": [w, h],
           "extent_mm": list(maps.extent_mm), "png_bits": png_bits, "conventions": CONVENTIONS,
           "maps": entries, "source": maps.metadata}
    write_bytes_atomic(folder / MANIFEST, (json.dumps(doc, indent=2) + "\n").encode("utf-8"))


def _manifest(folder: Path) -> dict[str, Any]:
    path = folder / MANIFEST
    if not path.exists():
        raise LumistageError(f"{folder}: not a Lumistage texture set (no {MANIFEST})")
    try:
        doc = json.loads(path.read_text(encoding="utf-8"))
    except json.JSONDecodeError as exc:
        raise FileFormatError(path, f"line {exc.lineno}", exc.msg) from None
    if not isinstance(doc, dict) or doc.get("format") != TEXTURE_SET_FORMAT:
        raise FileFormatError(path, "format", f"must be {TEXTURE_SET_FORMAT!r}")
    if doc.get("version") != TEXTURE_SET_VERSION:
        raise FileFormatError(path, "version", f"{doc.get('version')!r} is not supported")
    ext = doc.get("extent_mm")
    if not (isinstance(ext, list) and len(ext) == 4 and all(isinstance(v, int | float) for v in ext)):
        raise FileFormatError(path, "extent_mm", "must be [x0, y0, x1, y1]")
    if not isinstance(doc.get("maps"), dict):
        raise FileFormatError(path, "maps", "must be an object")
    return doc


def _file(folder: Path, doc: dict[str, Any], name: str, kind: str) -> Path:
    try:
        rel = doc["maps"][name][kind]["file"]
    except (KeyError, TypeError):
        raise FileFormatError(folder / MANIFEST, f"maps.{name}.{kind}.file", "missing") from None
    if not isinstance(rel, str) or Path(rel).name != rel:
        raise FileFormatError(folder / MANIFEST, f"maps.{name}.{kind}.file", "must be a file name")
    return folder / rel


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.maximum(np.linalg.norm(v, axis=-1, keepdims=True), 1e-12)


def load_texture_set(folder: str | Path, source: str = "exr") -> SvbrdfMaps:
    """Read a texture set back into maps, from its EXRs (exact) or its PNGs (quantised)."""
    folder = Path(folder)
    doc = _manifest(folder)
    if source == "exr":
        def get(name: str) -> np.ndarray:
            return read_exr(_file(folder, doc, name, "exr")).astype(np.float64)

        rho_d, rho_s = get("base_color"), get("specular_color")
        normal, tangent, alpha = get("normal"), get("tangent"), get("alpha")
    elif source == "png":
        def png(name: str) -> np.ndarray:
            return read_png(_file(folder, doc, name, "png"))

        scale = doc["maps"]["specular_color"]["png"].get("scale", 1.0)
        if not isinstance(scale, int | float) or scale <= 0:
            raise FileFormatError(folder / MANIFEST, "maps.specular_color.png.scale", "must be > 0")
        rho_d = srgb_to_linear(png("base_color"))
        rho_s = srgb_to_linear(png("specular_color")) * float(scale)
        normal = _unit(png("normal") * 2 - 1)
        tangent = _unit(png("tangent") * 2 - 1)
        alpha = png("roughness") ** 2
    else:
        raise LumistageError(f"texture set source must be 'exr' or 'png', got {source!r}")
    mask = None
    if "mask" in doc["maps"]:
        mask_file = _file(folder, doc, "mask", "exr" if source == "exr" else "png")
        mask = (read_exr(mask_file) if source == "exr" else read_png(mask_file)) > 0.5
    maps = SvbrdfMaps(normal=normal.astype(np.float32), tangent=tangent.astype(np.float32),
                      alpha_x=alpha[..., 0].astype(np.float32), alpha_y=alpha[..., 1].astype(np.float32),
                      rho_d=rho_d.astype(np.float32), rho_s=rho_s.astype(np.float32),
                      extent_mm=tuple(float(v) for v in doc["extent_mm"]),  # type: ignore[arg-type]
                      mask=mask)
    maps.validate(str(folder))
    return maps
