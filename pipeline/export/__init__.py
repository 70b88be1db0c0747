"""Export of SVBRDF maps for artists' tools: glTF 2.0, MaterialX and a plain texture set.

``export_maps(maps, fmt, out)`` is the one entry point the command line and the studio call;
the mapping of every parameter and what each target cannot represent is in docs/export.md.
It refuses an export beyond the memory budget, holds the output's lock (one writer at a
time), tidies what a killed export left, and lets each format write its files beside the
old ones and swap them in at the end: the output is the old export, the new one, or
visibly incomplete (no main file), never a mixture (docs/reliability.md).
"""

from __future__ import annotations

from pathlib import Path

from pipeline.errors import LumistageError
from pipeline.fileio import clean_stale_temps, output_lock, recover_folder, write_errors_named
from pipeline.maps.svbrdf import SvbrdfMaps
from pipeline.memory_budget import check_memory, export_estimate

FORMATS = ("gltf", "mtlx", "textures")
SUFFIXES = {"gltf": (".gltf", ".glb"), "mtlx": (".mtlx",), "textures": ("",)}


def default_output(fmt: str, maps_folder: str | Path) -> Path:
    """Where an export goes when no path is given: beside the maps folder, named after it."""
    folder = Path(maps_folder)
    name = folder.resolve().name or "maps"
    return {"gltf": folder.parent / f"{name}.glb", "mtlx": folder.parent / f"{name}.mtlx",
            "textures": folder.parent / f"{name}-textures"}[fmt]


def check_output(fmt: str, out: Path) -> None:
    """Refuse an output path of the wrong kind before anything is written."""
    if fmt not in FORMATS:
        raise LumistageError(f"unknown export format {fmt!r}: choose one of {', '.join(FORMATS)}")
    if fmt == "textures":
        if out.suffix:
            raise LumistageError(f"{out}: a texture set is written into a folder (no file suffix)")
        if out.exists() and not out.is_dir():
            raise LumistageError(f"{out}: exists and is a file; a texture set is written into a folder: "
                                 "give --out a folder path")
        return
    if out.suffix.lower() not in SUFFIXES[fmt]:
        raise LumistageError(f"{out}: a {'glTF' if fmt == 'gltf' else 'MaterialX'} export must end in "
                             f"{' or '.join(SUFFIXES[fmt])}")
    if out.is_dir():
        raise LumistageError(f"{out}: is a folder; give --out a file name ending in "
                             f"{' or '.join(SUFFIXES[fmt])}")


def _tidy(fmt: str, out: Path) -> None:
    """Remove what killed exports of ``out`` left (staging folders beside it, temporary files);
    a texture set replaced but not yet by its successor goes back in place."""
    if fmt == "textures":
        from pipeline.export.textures import carried_over

        recover_folder(out, carried_over)
        clean_stale_temps(out)
    else:
        recover_folder(out)
        clean_stale_temps(out.parent, prefix=out.stem)  # .NAME.gltf.*.tmp, .NAME_normal.png.*.tmp ...


def export_maps(maps: SvbrdfMaps, fmt: str, out: str | Path, png_bits: int | None = None) -> Path:
    """Write ``maps`` as ``fmt`` to ``out``; returns the main file written (or the manifest)."""
    out = Path(out)
    check_output(fmt, out)
    maps.validate()
    h, w = maps.shape
    check_memory(export_estimate(h * w), f"export of {w:,} x {h:,} texels", "export smaller maps")
    target = out.resolve() if fmt == "textures" else out  # the real folder is swapped, not a link to it
    with write_errors_named(target), output_lock(target, "export"):
        _tidy(fmt, target)
        if fmt == "gltf":
            from pipeline.export.gltf import export_gltf

            return export_gltf(maps, out, png_bits or 16)
        if fmt == "mtlx":
            from pipeline.export.materialx import export_mtlx

            return export_mtlx(maps, out)
        from pipeline.export.textures import export_texture_set

        return export_texture_set(maps, target, png_bits or 16)
