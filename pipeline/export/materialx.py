"""MaterialX 1.39 export: a standard_surface material whose inputs read float OpenEXR textures.

    base = 1, base_color          ρd (linear EXR, colorspace lin_rec709)
    specular = 1, specular_color  ρs (linear EXR; standard_surface's tint scales the whole lobe)
    specular_roughness            (αmax αmin)^(1/4)     (mx_roughness_anisotropy's inverse)
    specular_anisotropy           1 - αmin / αmax       (MaterialX clamps it to 0.98)
    specular_rotation             -(azimuth of the larger α) / 360° (MaterialX turns clockwise),
                                  nearest-texel filtered
    specular_IOR = 1.5            F0 = 0.04, as Lumistage's Schlick F0
    normal                        normalmap node of an (n + 1) / 2 EXR, OpenGL (+Y) convention
    opacity                       the maps' mask (RGB), only when some texels hold no measurement

The textures are written beside the .mtlx as ``<stem>_<map>.exr`` and referenced by file
name, so the folder moves as a whole. Apply the material to geometry whose u runs along the
sample's +x and v along +y with the tangent dP/du (MaterialX puts the UV origin at the image's
bottom-left, which is the sample's front-left corner).
"""

from __future__ import annotations

import unicodedata
import xml.etree.ElementTree as ET
from collections.abc import Callable
from functools import partial
from pathlib import Path

import numpy as np

from pipeline.errors import FileFormatError, LumistageError
from pipeline.export.conventions import (
    axis_from_angle,
    major_axis,
    mtlx_alphas,
    mtlx_axis_angle,
    mtlx_rotation,
    mtlx_roughness_anisotropy,
)
from pipeline.export.images import write_file_set
from pipeline.exr import read_exr, write_exr
from pipeline.fileio import write_errors_named
from pipeline.maps.svbrdf import SvbrdfMaps

MTLX_VERSION = "1.39"
IOR = 1.5
# input of standard_surface -> (texture name, MaterialX type, colorspace or None, filter)
_IMAGE_INPUTS = {
    "base_color": ("base_color", "color3", "lin_rec709", "linear"),
    "specular_color": ("specular_color", "color3", "lin_rec709", "linear"),
    "specular_roughness": ("roughness", "float", None, "linear"),
    "specular_anisotropy": ("anisotropy", "float", None, "linear"),
    "specular_rotation": ("rotation", "float", None, "closest"),
}
OPTIONAL_TEXTURES = ("opacity",)  # written only for maps with unmeasured texels


def mtlx_textures(maps: SvbrdfMaps) -> dict[str, np.ndarray]:
    """The EXR images the document references, linear float."""
    axis, a_major, a_minor = major_axis(maps.normal, maps.tangent, maps.alpha_x, maps.alpha_y)
    rough, aniso = mtlx_roughness_anisotropy(a_major, a_minor)
    out = {"base_color": maps.rho_d, "specular_color": maps.rho_s, "roughness": rough,
           "anisotropy": aniso, "rotation": mtlx_rotation(axis),
           "normal": (np.asarray(maps.normal, dtype=np.float64) + 1) / 2}
    if maps.mask is not None and not bool(np.all(maps.mask)):
        # three equal channels: a one-channel file read as color3 would give (m, 0, 0)
        out["opacity"] = np.repeat(maps.mask[..., None].astype(np.float32), 3, axis=-1)
    return out


def _safe_char(ch: str) -> str:
    base = "".join(c for c in unicodedata.normalize("NFKD", ch) if not unicodedata.combining(c))
    return base if base.isascii() and (base.isalnum() or base == "_") else "_"


def _safe_name(text: str) -> str:
    """A valid MaterialX identifier (ASCII letters, digits and _, not starting with a digit)
    that stays readable: accents are dropped (é -> e), any other character becomes _."""
    out = "".join(_safe_char(ch) for ch in text)
    return out if out and not out[0].isdigit() else f"m_{out}"


def build_mtlx(name: str, files: dict[str, str]) -> ET.Element:
    """The <materialx> element: image nodes, a normalmap, standard_surface, surfacematerial."""
    ident = _safe_name(name)
    root = ET.Element("materialx", {"version": MTLX_VERSION, "colorspace": "lin_rec709"})
    root.append(ET.Comment(" Lumistage SVBRDF export: mapping and limits in docs/export.md "))

    def image(node: str, texture: str, mtype: str, colorspace: str | None, filt: str) -> None:
        el = ET.SubElement(root, "image", {"name": node, "type": mtype})
        attrs = {"name": "file", "type": "filename", "value": files[texture]}
        if colorspace:
            attrs["colorspace"] = colorspace
        ET.SubElement(el, "input", attrs)
        ET.SubElement(el, "input", {"name": "uaddressmode", "type": "string", "value": "clamp"})
        ET.SubElement(el, "input", {"name": "vaddressmode", "type": "string", "value": "clamp"})
        ET.SubElement(el, "input", {"name": "filtertype", "type": "string", "value": filt})

    inputs = dict(_IMAGE_INPUTS)
    if "opacity" in files:
        inputs["opacity"] = ("opacity", "color3", None, "closest")
    for inp, (texture, mtype, cs, filt) in inputs.items():
        image(f"{ident}_{inp}", texture, mtype, cs, filt)
    image(f"{ident}_normal_texture", "normal", "vector3", None, "linear")
    nm = ET.SubElement(root, "normalmap", {"name": f"{ident}_normalmap", "type": "vector3"})
    ET.SubElement(nm, "input", {"name": "in", "type": "vector3", "nodename": f"{ident}_normal_texture"})

    shader = ET.SubElement(root, "standard_surface", {"name": f"SR_{ident}", "type": "surfaceshader"})

    def value(inp: str, mtype: str, v: str) -> None:
        ET.SubElement(shader, "input", {"name": inp, "type": mtype, "value": v})

    value("base", "float", "1")
    value("diffuse_roughness", "float", "0")
    value("metalness", "float", "0")
    value("specular", "float", "1")
    value("specular_IOR", "float", f"{IOR:g}")
    for inp, (_, mtype, _cs, _f) in inputs.items():
        ET.SubElement(shader, "input", {"name": inp, "type": mtype, "nodename": f"{ident}_{inp}"})
    ET.SubElement(shader, "input", {"name": "normal", "type": "vector3", "nodename": f"{ident}_normalmap"})
    # the name as given, for the material browsers that show a uiname
    mat = ET.SubElement(root, "surfacematerial", {"name": f"M_{ident}", "type": "material", "uiname": name})
    ET.SubElement(mat, "input", {"name": "surfaceshader", "type": "surfaceshader",
                                 "nodename": f"SR_{ident}"})
    return root


def export_mtlx(maps: SvbrdfMaps, path: str | Path) -> Path:
    """Write ``path`` (.mtlx) and its EXR textures beside it; the document is moved in last."""
    path = Path(path)
    if path.suffix.lower() != ".mtlx":
        raise LumistageError(f"{path}: a MaterialX export must end in .mtlx")
    maps.validate()
    with write_errors_named(path):
        path.parent.mkdir(parents=True, exist_ok=True)
    textures = mtlx_textures(maps)
    files = {texture: f"{path.stem}_{texture}.exr" for texture in textures}
    writes: dict[str, bytes | Callable[[Path], None]] = {
        files[texture]: partial(write_exr, image=arr) for texture, arr in textures.items()}
    root = build_mtlx(path.stem, files)
    ET.indent(root)
    writes[path.name] = ('<?xml version="1.0"?>\n' + ET.tostring(root, encoding="unicode") + "\n").encode()
    # an earlier export's texture this one does not have (the opacity of maps with holes)
    obsolete = tuple(f"{path.stem}_{t}.exr" for t in OPTIONAL_TEXTURES if t not in files)
    write_file_set(path, writes, obsolete)
    return path


def load_mtlx_maps(path: str | Path, extent_mm: tuple[float, float, float, float]) -> SvbrdfMaps:
    """Invert the export (MaterialX's own formulas) for a document written by :func:`export_mtlx`.

    A material has no size, so the caller gives the extent (the source maps' extent_mm).
    """
    path = Path(path)
    if not path.exists():
        raise LumistageError(f"{path}: MaterialX document not found")
    try:
        root = ET.parse(path).getroot()
    except ET.ParseError as exc:
        raise FileFormatError(path, "XML", str(exc)) from None
    nodes = {el.get("name"): el for el in root}
    shader = root.find("standard_surface")
    if root.tag != "materialx" or shader is None:
        raise FileFormatError(path, "standard_surface", "no standard_surface shader in the document")
    inputs = {el.get("name"): el for el in shader.findall("input")}

    def constant(name: str, default: float) -> float:
        el = inputs.get(name)
        return default if el is None or el.get("value") is None else float(el.get("value", default))

    def texture(name: str) -> np.ndarray:
        el = inputs.get(name)
        node = nodes.get(el.get("nodename")) if el is not None else None
        if node is not None and node.tag == "normalmap":
            src = node.find("input[@name='in']")
            node = nodes.get(src.get("nodename")) if src is not None else None
        file_el = node.find("input[@name='file']") if node is not None else None
        if file_el is None or not file_el.get("value"):
            raise FileFormatError(path, f"standard_surface.{name}", "is not connected to an image file")
        fname = file_el.get("value", "")
        if Path(fname).name != fname:
            raise FileFormatError(path, f"{name}.file", "must be a file name beside the .mtlx")
        return read_exr(path.with_name(fname)).astype(np.float64)

    if constant("metalness", 0.0) != 0.0:
        raise FileFormatError(path, "metalness", "a metallic material is not Lumistage's BRDF")
    rho_d = texture("base_color") * constant("base", 1.0)
    rho_s = texture("specular_color") * constant("specular", 1.0)
    n = texture("normal") * 2 - 1
    n /= np.maximum(np.linalg.norm(n, axis=-1, keepdims=True), 1e-12)
    a_t, a_b = mtlx_alphas(texture("specular_roughness"), texture("specular_anisotropy"))
    phi = mtlx_axis_angle(texture("specular_rotation"))
    mask = texture("opacity")[..., 0] > 0.5 if "opacity" in inputs else None
    maps = SvbrdfMaps(normal=n.astype(np.float32), tangent=axis_from_angle(phi, n).astype(np.float32),
                      alpha_x=a_t.astype(np.float32), alpha_y=a_b.astype(np.float32),
                      rho_d=rho_d.astype(np.float32), rho_s=rho_s.astype(np.float32),
                      extent_mm=extent_mm, mask=mask)
    maps.validate(str(path))
    return maps
