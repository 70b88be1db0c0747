"""What an export changes, measured with the renderer.

Two comparisons per export, each against ``pipeline.maps.render.render_maps`` of the source maps
under a fixed set of point lights and views (STANDARD_SETUPS, mm, lights of default power):

* ``roundtrip``: the exported files read back (the exact inverse of the mapping) and rendered
  with Lumistage's own BRDF. Zero but for quantisation where the format can represent the
  material; clipping (ρ > 1, anisotropy beyond the target's range) shows up here.
* ``target``: the same read-back parameters rendered with the target's own BRDF
  (pipeline.export.targets): what an artist's renderer shows differs from Lumistage by this.
  ``target_geometric_frame``: the same with the anisotropy frame built from the geometric
  tangent frame, as the KHR sample code does (normal maps then move the highlight); glTF only, since
  MaterialX's BSDFs orthonormalise the tangent against the shading normal.

Errors are relative RMSE, sqrt(Σ (a - b)² / Σ b²) over every texel, colour and setup, and the
peak-relative maximum, max |a - b| / max b, per setup, worst setup reported.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from pipeline.maps.svbrdf import SvbrdfMaps

# (light position, view position), mm: the rig's camera with the mirror light, the camera with
# a light overhead, from the side and low (grazing), and a view from straight above.
STANDARD_SETUPS: list[tuple[tuple[float, float, float], tuple[float, float, float]]] = [
    ((0.0, 200.0, 200.0), (0.0, -200.0, 200.0)),
    ((0.0, 0.0, 300.0), (0.0, -200.0, 200.0)),
    ((200.0, 0.0, 120.0), (0.0, -200.0, 200.0)),
    ((-250.0, 80.0, 50.0), (0.0, -200.0, 200.0)),
    ((60.0, 40.0, 250.0), (0.0, 0.0, 400.0)),
]

Shader = Callable[..., np.ndarray]


def render_reference(maps: SvbrdfMaps, light: tuple[float, float, float],
                     view: tuple[float, float, float]) -> np.ndarray:
    from pipeline.maps.render import PointLight, render_maps

    return render_maps(maps, PointLight(light), view, dtype=_float64())


def _float64() -> Any:
    import torch

    return torch.float64


def _shader_of(shade: Shader, geometric: bool) -> Callable[[SvbrdfMaps, tuple, tuple], np.ndarray]:
    from pipeline.maps.render import default_power

    def run(maps: SvbrdfMaps, light: tuple, view: tuple) -> np.ndarray:
        return shade(maps, np.asarray(light, float), default_power(np.asarray(light, float)),
                     np.asarray(view, float), geometric_frame=geometric)

    return run


def compare(reference: list[np.ndarray], test: list[np.ndarray]) -> dict[str, float]:
    num = sum(float(np.sum((a.astype(np.float64) - b) ** 2)) for a, b in zip(test, reference, strict=True))
    den = sum(float(np.sum(b.astype(np.float64) ** 2)) for b in reference)
    peak = max(float(np.max(np.abs(a.astype(np.float64) - b)) / max(float(np.max(b)), 1e-12))
               for a, b in zip(test, reference, strict=True))
    return {"rel_rmse": (num / max(den, 1e-30)) ** 0.5, "peak_rel_max": peak}


def reimport(fmt: str, path: Path, source: SvbrdfMaps, texture_source: str = "png") -> SvbrdfMaps:
    """Read an export back into maps (texture sets from their PNGs or EXRs)."""
    if fmt == "gltf":
        from pipeline.export.gltf import load_gltf_maps

        return load_gltf_maps(path)
    if fmt == "mtlx":
        from pipeline.export.materialx import load_mtlx_maps

        return load_mtlx_maps(path, source.extent_mm)
    from pipeline.export.textures import load_texture_set

    return load_texture_set(path.parent if path.name == "textures.json" else path, texture_source)


def measure_export(source: SvbrdfMaps, fmt: str, path: Path,
                   setups: list | None = None) -> dict[str, dict[str, float]]:
    """{"roundtrip": errors, "target": errors (glTF and MaterialX only)} for an export at path."""
    from pipeline.export.targets import shade_gltf, shade_mtlx_lobes

    setups = STANDARD_SETUPS if setups is None else setups
    src = _masked(source)
    ref = [render_reference(src, lp, vp) for lp, vp in setups]
    report: dict[str, dict[str, float]] = {}
    sources = ["png", "exr"] if fmt == "textures" else [None]
    for tex_src in sources:
        back = _masked(reimport(fmt, path, source, tex_src or "png"), source.mask)
        key = "roundtrip" if tex_src is None else f"roundtrip_{tex_src}"
        report[key] = compare(ref, [render_reference(back, lp, vp) for lp, vp in setups])
        shade = {"gltf": shade_gltf, "mtlx": shade_mtlx_lobes}.get(fmt)
        if shade is None:
            continue
        mask = None if source.mask is None else source.mask[..., None]
        frames = [("target", False)] + ([("target_geometric_frame", True)] if fmt == "gltf" else [])
        for key, geometric in frames:
            run = _shader_of(shade, geometric)
            imgs = [run(back, lp, vp) for lp, vp in setups]
            if mask is not None:
                imgs = [np.where(mask, im, 0.0) for im in imgs]
            report[key] = compare(ref, imgs)
    return report


def _masked(maps: SvbrdfMaps, mask: np.ndarray | None = None) -> SvbrdfMaps:
    if mask is None:
        return maps
    from dataclasses import replace

    return replace(maps, mask=mask)
