"""Export of SVBRDF maps for artists' tools: glTF 2.0, MaterialX and a plain texture set.

``export_maps(maps, fmt, out)`` is the one entry point the command line and the studio call;
the mapping of every parameter and what each target cannot represent is in docs/export.md.
"""

from __future__ import annotations

from pathlib import Path

from pipeline.errors import LumistageError
from pipeline.maps.svbrdf import SvbrdfMaps

FORMATS = ("gltf", "mtlx", "textures")
SUFFIXES = {"gltf": (".gltf", ".glb"), "mtlx": (".mtlx",), "textures": ("",)}


def default_output(fmt: str, maps_folder: str | Path) -> Path:
    """Where an export goes when no path is given: beside the maps folder, named after it."""
    folder = Path(maps_folder)
    name = folder.resolve().name or "maps"
    return {"gltf": folder.parent / f"{name}.glb", "mtlx": folder.parent / f"{name}.mtlx",
            "textures": folder.parent / f"{name}-textures"}[fmt]


def export_maps(maps: SvbrdfMaps, fmt: str, out: str | Path, png_bits: int | None = None) -> Path:
    """Write ``maps`` as ``fmt`` to ``out``; returns the main file written (or the manifest)."""
    out = Path(out)
    if fmt == "gltf":
        from pipeline.export.gltf import export_gltf

        return export_gltf(maps, out, png_bits or 16)
    if fmt == "mtlx":
        from pipeline.export.materialx import export_mtlx

        return export_mtlx(maps, out)
    if fmt == "textures":
        from pipeline.export.textures import export_texture_set

        if out.suffix:
            raise LumistageError(f"{out}: a texture set is written into a folder (no file suffix)")
        return export_texture_set(maps, out, png_bits or 16)
    raise LumistageError(f"unknown export format {fmt!r}: choose one of {', '.join(FORMATS)}")
