"""glTF 2.0 export: the sample as a textured quad with a metal-rough material.

The quad has the sample's size in metres (glTF's unit), lies in the glTF ground plane
(glTF is +Y up: Lumistage's (x, y, z) in mm become glTF (x, z, -y) / 1000) and faces +Y.
Its TANGENT is +x and its bitangent cross(N, T) · w = +y of the sample, i.e. image up, so
the normal texture is an OpenGL (+Y) normal map and the anisotropy directions are in the
sample's (x, y). UV (0, 0) is the top-left texel (row 0 = the back edge, max y).

Material (docs/export.md has the derivation and the error of each step):
    baseColorTexture          ρd, sRGB (clipped to 1); A = the maps' mask with alphaMode MASK
                              when some texels hold no measurement
    metallicRoughnessTexture  G = roughness = sqrt(min α), B = metallic = 0 (metallicFactor 0)
    normalTexture             (n + 1) / 2
    KHR_materials_anisotropy  RG = direction of the larger α, B = strength (strength factor 1)
    KHR_materials_specular    A = specular k = min(max ρs, 1), RGB (sRGB) = specular colour
                              c = ρs / k over specularColorFactor S = max(1, max c)

``.gltf`` writes the JSON, a ``.bin`` and PNGs beside it; ``.glb`` one self-contained file.
"""

from __future__ import annotations

import json
import struct
from pathlib import Path
from typing import Any

import numpy as np

from pipeline.errors import FileFormatError, LumistageError
from pipeline.export.conventions import (
    axis_angle,
    axis_from_angle,
    gltf_alphas,
    gltf_roughness_anisotropy,
    gltf_specular,
    linear_to_srgb,
    major_axis,
    srgb_to_linear,
)
from pipeline.export.images import decode_png, encode_png, write_bytes_atomic, write_file_set
from pipeline.fileio import write_errors_named
from pipeline.maps.svbrdf import SvbrdfMaps

EXTENSIONS = ["KHR_materials_anisotropy", "KHR_materials_specular"]
TEXTURES = ["base_color", "metallic_roughness", "normal", "anisotropy", "specular"]
_FLOAT, _USHORT = 5126, 5123
_ARRAY_BUFFER, _ELEMENT_ARRAY_BUFFER = 34962, 34963
_GLB_MAGIC, _GLB_JSON, _GLB_BIN = 0x46546C67, 0x4E4F534A, 0x004E4942


def gltf_textures(maps: SvbrdfMaps) -> tuple[dict[str, np.ndarray], float]:
    """The five texture images as [0, 1] arrays (sRGB-encoded where glTF says so), and the
    specularColorFactor S (≥ 1) that scales the specular colour texture back to c = ρs / k."""
    axis, a_major, a_minor = major_axis(maps.normal, maps.tangent, maps.alpha_x, maps.alpha_y)
    rough, strength = gltf_roughness_anisotropy(a_major, a_minor)
    phi = axis_angle(axis)
    k, colour = gltf_specular(maps.rho_s)
    scale = float(max(1.0, np.max(colour)))
    ones = np.ones_like(rough)
    base = linear_to_srgb(maps.rho_d)
    if has_holes(maps):  # unmeasured texels become transparent (alphaMode MASK)
        base = np.concatenate([base, maps.mask[..., None].astype(np.float64)], axis=-1)  # type: ignore[index]
    images = {
        "base_color": base,
        "metallic_roughness": np.stack([ones, rough, np.zeros_like(rough)], axis=-1),
        "normal": (np.asarray(maps.normal, dtype=np.float64) + 1) / 2,
        "anisotropy": np.stack([(np.cos(phi) + 1) / 2, (np.sin(phi) + 1) / 2, strength], axis=-1),
        "specular": np.concatenate([linear_to_srgb(colour / scale), k[..., None]], axis=-1),
    }
    return images, scale


def has_holes(maps: SvbrdfMaps) -> bool:
    return maps.mask is not None and not bool(np.all(maps.mask))


def _quad(extent_mm: tuple[float, float, float, float]) -> dict[str, np.ndarray]:
    x0, y0, x1, y1 = (v / 1000.0 for v in extent_mm)
    # corners in UV order (0,0) (1,0) (1,1) (0,1): back-left, back-right, front-right, front-left
    pos = np.array([[x0, 0, -y1], [x1, 0, -y1], [x1, 0, -y0], [x0, 0, -y0]], dtype=np.float32)
    return {
        "POSITION": pos,
        "NORMAL": np.tile(np.array([0, 1, 0], np.float32), (4, 1)),
        "TANGENT": np.tile(np.array([1, 0, 0, 1], np.float32), (4, 1)),
        "TEXCOORD_0": np.array([[0, 0], [1, 0], [1, 1], [0, 1]], dtype=np.float32),
        "indices": np.array([0, 2, 1, 0, 3, 2], dtype=np.uint16),  # counter-clockwise seen from +Y
    }


def _pad4(data: bytes, fill: bytes = b"\0") -> bytes:
    return data + fill * (-len(data) % 4)


def build_gltf(maps: SvbrdfMaps, name: str, png_bits: int = 16, embed_images: bool = False
               ) -> tuple[dict[str, Any], bytes, dict[str, bytes]]:
    """(glTF JSON, binary buffer, {image name: PNG bytes}); embedded images live in the buffer."""
    maps.validate()
    quad = _quad(maps.extent_mm)
    blob = bytearray()
    views: list[dict[str, Any]] = []
    accessors: list[dict[str, Any]] = []

    def add_view(data: bytes, target: int | None) -> int:
        views.append({"buffer": 0, "byteOffset": len(blob), "byteLength": len(data)})
        if target is not None:
            views[-1]["target"] = target
        blob.extend(_pad4(data))
        return len(views) - 1

    attributes: dict[str, int] = {}
    for key in ("POSITION", "NORMAL", "TANGENT", "TEXCOORD_0"):
        arr = quad[key]
        acc: dict[str, Any] = {"bufferView": add_view(arr.tobytes(), _ARRAY_BUFFER),
                               "componentType": _FLOAT, "count": int(arr.shape[0]),
                               "type": f"VEC{arr.shape[1]}"}
        if key == "POSITION":
            acc["min"] = [float(v) for v in arr.min(axis=0)]
            acc["max"] = [float(v) for v in arr.max(axis=0)]
        accessors.append(acc)
        attributes[key] = len(accessors) - 1
    idx = quad["indices"]
    accessors.append({"bufferView": add_view(idx.tobytes(), _ELEMENT_ARRAY_BUFFER),
                      "componentType": _USHORT, "count": int(idx.size), "type": "SCALAR",
                      "min": [int(idx.min())], "max": [int(idx.max())]})

    textures, colour_scale = gltf_textures(maps)
    pngs = {t: encode_png(img, png_bits) for t, img in textures.items()}
    images: list[dict[str, Any]] = []
    for t in TEXTURES:
        if embed_images:
            images.append({"name": t, "bufferView": add_view(pngs[t], None), "mimeType": "image/png"})
        else:
            images.append({"name": t, "uri": f"{name}_{t}.png"})
    tex = {t: i for i, t in enumerate(TEXTURES)}
    material = {
        "name": name,
        "pbrMetallicRoughness": {
            "baseColorFactor": [1.0, 1.0, 1.0, 1.0],
            "baseColorTexture": {"index": tex["base_color"]},
            "metallicFactor": 0.0,
            "roughnessFactor": 1.0,
            "metallicRoughnessTexture": {"index": tex["metallic_roughness"]},
        },
        "normalTexture": {"index": tex["normal"], "scale": 1.0},
        **({"alphaMode": "MASK", "alphaCutoff": 0.5} if has_holes(maps) else {}),
        "extensions": {
            "KHR_materials_anisotropy": {"anisotropyStrength": 1.0, "anisotropyRotation": 0.0,
                                         "anisotropyTexture": {"index": tex["anisotropy"]}},
            "KHR_materials_specular": {"specularFactor": 1.0,
                                       "specularTexture": {"index": tex["specular"]},
                                       "specularColorFactor": [colour_scale] * 3,
                                       "specularColorTexture": {"index": tex["specular"]}},
        },
        "extras": {"lumistage": {
            "brdf": "rho_d/pi + rho_s D F G / (4 cos_i cos_o), anisotropic GGX, Schlick F0 = 0.04",
            "mapping": "docs/export.md", "extent_mm": list(maps.extent_mm),
            "png_bits": png_bits, "source": maps.metadata}},
    }
    doc: dict[str, Any] = {
        "asset": {"version": "2.0", "generator": "Lumistage export"},
        "extensionsUsed": list(EXTENSIONS),
        "scene": 0,
        "scenes": [{"name": name, "nodes": [0]}],
        "nodes": [{"name": name, "mesh": 0}],
        "meshes": [{"name": name, "primitives": [{"attributes": attributes,
                                                  "indices": len(accessors) - 1,
                                                  "material": 0, "mode": 4}]}],
        "materials": [material],
        "samplers": [{"magFilter": 9729, "minFilter": 9987, "wrapS": 33071, "wrapT": 33071}],
        "textures": [{"sampler": 0, "source": i} for i in range(len(TEXTURES))],
        "images": images,
        "accessors": accessors,
        "bufferViews": views,
        "buffers": [{"byteLength": len(blob)}],
    }
    if not embed_images:
        doc["buffers"][0]["uri"] = f"{name}.bin"
    return doc, bytes(blob), ({} if embed_images else pngs)


def export_gltf(maps: SvbrdfMaps, path: str | Path, png_bits: int = 16) -> Path:
    """Write ``path`` (.gltf with .bin and PNGs beside it, or a self-contained .glb)."""
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in (".gltf", ".glb"):
        raise LumistageError(f"{path}: a glTF export must end in .gltf or .glb")
    with write_errors_named(path):
        path.parent.mkdir(parents=True, exist_ok=True)
    name = path.stem
    doc, blob, pngs = build_gltf(maps, name, png_bits, embed_images=suffix == ".glb")
    if suffix == ".glb":  # one file, written atomically
        js = _pad4(json.dumps(doc, separators=(",", ":")).encode("utf-8"), b" ")
        body = (struct.pack("<II", len(js), _GLB_JSON) + js
                + struct.pack("<II", len(blob), _GLB_BIN) + blob)
        with write_errors_named(path):
            write_bytes_atomic(path, struct.pack("<III", _GLB_MAGIC, 2, 12 + len(body)) + body)
        return path
    # the set is written beside the old one, then moved in with the .gltf last
    files = {f"{name}_{t}.png": data for t, data in pngs.items()}
    files[f"{name}.bin"] = blob
    files[path.name] = (json.dumps(doc, indent=2) + "\n").encode("utf-8")
    write_file_set(path, files)
    return path


# ---- reading back (for the round-trip check) ---------------------------------------------------

def _read_container(path: Path) -> tuple[dict[str, Any], bytes | None]:
    data = path.read_bytes() if path.exists() else None
    if data is None:
        raise LumistageError(f"{path}: glTF file not found")
    if data[:4] == b"glTF":
        _magic, version, length = struct.unpack_from("<III", data, 0)
        if version != 2 or length != len(data):
            raise FileFormatError(path, "header", "not a glTF 2.0 binary of the stated length")
        jlen, jtype = struct.unpack_from("<II", data, 12)
        if jtype != _GLB_JSON:
            raise FileFormatError(path, "chunk 0", "first chunk must be JSON")
        doc = json.loads(data[20:20 + jlen].decode("utf-8"))
        off = 20 + jlen
        blob = None
        if off + 8 <= len(data):
            blen, btype = struct.unpack_from("<II", data, off)
            if btype == _GLB_BIN:
                blob = data[off + 8:off + 8 + blen]
        return doc, blob
    try:
        return json.loads(data.decode("utf-8")), None
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise FileFormatError(path, "JSON", str(exc)) from None


def _buffer(doc: dict[str, Any], path: Path, blob: bytes | None) -> bytes:
    buf = doc["buffers"][0]
    if "uri" in buf:
        uri = buf["uri"]
        if Path(uri).name != uri:
            raise FileFormatError(path, "buffers[0].uri", "must be a file name beside the .gltf")
        return (path.parent / uri).read_bytes()
    if blob is None:
        raise FileFormatError(path, "buffers[0]", "no uri and no binary chunk")
    return blob


def _image(doc: dict[str, Any], path: Path, buffer: bytes, texture_index: int) -> np.ndarray:
    image = doc["images"][doc["textures"][texture_index]["source"]]
    if "uri" in image:
        uri = image["uri"]
        if Path(uri).name != uri:
            raise FileFormatError(path, "images.uri", f"{uri!r} must be a file name beside the .gltf")
        file = path.parent / uri
        if not file.exists():
            raise LumistageError(f"{file}: texture of {path.name} not found")
        return decode_png(file.read_bytes(), str(file))
    view = doc["bufferViews"][image["bufferView"]]
    start = view.get("byteOffset", 0)
    return decode_png(buffer[start:start + view["byteLength"]], f"{path} image {image.get('name')}")


def load_gltf_maps(path: str | Path) -> SvbrdfMaps:
    """Invert the export: the maps a Lumistage-written glTF material stands for."""
    path = Path(path)
    doc, blob = _read_container(path)
    try:
        if doc["asset"]["version"] != "2.0":
            raise FileFormatError(path, "asset.version", "must be '2.0'")
        mat = doc["materials"][0]
        pbr = mat["pbrMetallicRoughness"]
        ext = mat.get("extensions", {})
        aniso = ext["KHR_materials_anisotropy"]
        spec = ext["KHR_materials_specular"]
        pos_acc = doc["accessors"][doc["meshes"][0]["primitives"][0]["attributes"]["POSITION"]]
        lo, hi = pos_acc["min"], pos_acc["max"]
    except (KeyError, IndexError, TypeError) as exc:
        raise FileFormatError(path, str(exc).strip("'"), "missing from the glTF material or mesh"
                              ) from None
    if float(pbr.get("metallicFactor", 1.0)) != 0.0:
        raise FileFormatError(path, "metallicFactor", "a metallic material is not Lumistage's BRDF")
    buffer = _buffer(doc, path, blob)

    def tex(info: dict[str, Any]) -> np.ndarray:
        return _image(doc, path, buffer, int(info["index"]))

    base_rgba = tex(pbr["baseColorTexture"])
    base = srgb_to_linear(base_rgba[..., :3]) * np.asarray(pbr.get("baseColorFactor", [1, 1, 1, 1])[:3])
    mask = None
    if mat.get("alphaMode") == "MASK" and base_rgba.shape[-1] == 4:
        mask = base_rgba[..., 3] >= float(mat.get("alphaCutoff", 0.5))
    rough = tex(pbr["metallicRoughnessTexture"])[..., 1] * float(pbr.get("roughnessFactor", 1.0))
    n = tex(mat["normalTexture"])[..., :3] * 2 - 1
    n[..., :2] *= float(mat["normalTexture"].get("scale", 1.0))
    n /= np.maximum(np.linalg.norm(n, axis=-1, keepdims=True), 1e-12)
    an = tex(aniso["anisotropyTexture"])
    strength = an[..., 2] * float(aniso.get("anisotropyStrength", 0.0))
    phi = np.arctan2(an[..., 1] * 2 - 1, an[..., 0] * 2 - 1) + float(aniso.get("anisotropyRotation", 0.0))
    sp = tex(spec["specularTexture"])
    spc = tex(spec["specularColorTexture"])
    k = sp[..., 3] * float(spec.get("specularFactor", 1.0))
    colour = srgb_to_linear(spc[..., :3]) * np.asarray(spec.get("specularColorFactor", [1, 1, 1]))
    a_t, a_b = gltf_alphas(rough, strength)
    extent = (lo[0] * 1000, -hi[2] * 1000, hi[0] * 1000, -lo[2] * 1000)
    maps = SvbrdfMaps(normal=n.astype(np.float32),
                      tangent=axis_from_angle(phi, n).astype(np.float32),
                      alpha_x=a_t.astype(np.float32), alpha_y=a_b.astype(np.float32),
                      rho_d=base.astype(np.float32), rho_s=(k[..., None] * colour).astype(np.float32),
                      extent_mm=tuple(float(v) for v in extent),  # type: ignore[arg-type]
                      mask=mask)
    maps.validate(str(path))
    return maps
