"""A FitResult over an image grid as SVBRDF texture maps (pipeline.maps.svbrdf.SvbrdfMaps).

The fitted points are the texels of an H x W grid in row-major order, either all of them
or, with ``mask``, only the texels where ``mask`` is true (again row-major). Texels
without a point get the neutral defaults: flat normal, tangent +x, α = DEFAULT_ALPHA,
zero albedos, zero residual and the DARK flag; ``maps.mask`` says which texels are real.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from pipeline.errors import LumistageError
from pipeline.fit.fitter import DEFAULT_ALPHA, FitResult
from pipeline.fit.flags import FitFlags
from pipeline.maps.svbrdf import SvbrdfMaps


def result_to_maps(result: FitResult, shape: tuple[int, int], extent_mm: tuple[float, float, float, float],
                   mask: np.ndarray | None = None, metadata: dict[str, Any] | None = None) -> SvbrdfMaps:
    h, w = shape
    if mask is None:
        mask = np.ones((h, w), dtype=bool)
    mask = np.asarray(mask, dtype=bool)
    if mask.shape != (h, w):
        raise LumistageError(f"mask: shape {mask.shape} does not match the map size {(h, w)}")
    count = int(mask.sum())
    if len(result) != count:
        raise LumistageError(f"fit result: {len(result)} points for {count} texels of the mask")
    sel = mask.reshape(-1)

    def fill(values: np.ndarray, default: Any, dtype: Any = np.float32) -> np.ndarray:
        out = np.empty((h * w, *values.shape[1:]), dtype=dtype)
        out[...] = default
        out[sel] = values
        return out.reshape(h, w, *values.shape[1:])

    return SvbrdfMaps(
        normal=fill(result.normal, (0.0, 0.0, 1.0)),
        tangent=fill(result.tangent, (1.0, 0.0, 0.0)),
        alpha_x=fill(result.alpha_x, DEFAULT_ALPHA),
        alpha_y=fill(result.alpha_y, DEFAULT_ALPHA),
        rho_d=fill(result.rho_d, 0.0),
        rho_s=fill(result.rho_s, 0.0),
        extent_mm=tuple(float(v) for v in extent_mm),  # type: ignore[arg-type]
        residual=fill(result.residual, 0.0),
        flags=fill(result.flags, int(FitFlags.DARK), np.uint32),
        mask=mask.copy(),
        metadata=dict(metadata or {}),
    )


def maps_to_points(maps: SvbrdfMaps) -> tuple[np.ndarray, np.ndarray]:
    """Row-major texel positions (H*W, 3) mm and the texel mask flattened: the inverse layout."""
    mask = maps.mask if maps.mask is not None else np.ones(maps.shape, dtype=bool)
    return maps.positions().reshape(-1, 3)[mask.reshape(-1)], mask
