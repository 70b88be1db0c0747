"""The fitter's per-point screening by the compiled kernels where they run (pipeline.fit.
screen_kernel), by torch elsewhere: the grey target of a chunk whose entries all count, and
each point's lit-LED count and flat diffuse reference (its DARK and FEW_SAMPLES tests)."""

from __future__ import annotations

import math

import numpy as np
import torch

from pipeline.fit import kernels
from pipeline.fit.model import PointGeometry


def _compiled(t: torch.Tensor) -> bool:
    return t.device.type == "cpu" and kernels.available()


def clean_grey(rgb: torch.Tensor, saturation: float | None) -> torch.Tensor | None:
    """The channel mean (n, c) of lumitexels ``rgb`` (n, C, c) when every entry of every point is
    finite and unclipped (all weights 1), else None: then the exact torch path
    (fitter._entry_weights) weighs the entries. None off the compiled kernels too."""
    if not _compiled(rgb):
        return None
    from pipeline.fit.screen_kernel import grey_and_clipping

    x = rgb.contiguous().numpy()
    n, _, c = x.shape
    grey = np.empty((n, c), x.dtype)
    out = np.empty((n, 2), np.int64)
    limit = -1.0 if saturation is None else float(saturation)

    def run(sl: slice) -> None:
        grey_and_clipping(x[sl], limit, grey[sl], out[sl])

    kernels.parallel_points(run, n, torch.get_num_threads())
    return None if out.any() else torch.from_numpy(grey)


def lit_reference(geo: PointGeometry) -> tuple[torch.Tensor, torch.Tensor]:
    """Per point (n,): what a flat diffuse point of unit albedo there returns (its norm; 0 with
    the view below the plane) and how many LEDs light it (led_factor > 0)."""
    if not _compiled(geo.led_factor):
        ref = torch.linalg.vector_norm(geo.led_factor * torch.clamp(geo.wi[:, 2], min=0), dim=-1) / math.pi
        # the count as a float sum (exact below 2^24): 5x faster than a bool one
        return ref * (geo.wo[:, 2] > 0), (geo.led_factor > 0).to(geo.led_factor.dtype).sum(dim=-1)
    from pipeline.fit.screen_kernel import lit_reference as kernel

    lf, wi, wo = (t.contiguous().numpy() for t in (geo.led_factor, geo.wi, geo.wo))
    out = np.empty((lf.shape[0], 2))

    def run(sl: slice) -> None:
        kernel(lf[sl], wi[sl], wo[sl], out[sl])

    kernels.parallel_points(run, lf.shape[0], torch.get_num_threads())
    dt = geo.led_factor.dtype
    return torch.from_numpy(out[:, 0]).to(dt), torch.from_numpy(out[:, 1]).to(dt)
