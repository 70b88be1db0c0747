"""Small synthetic SVBRDF maps for the export tests (helpers only, no tests): every parameter varies."""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from pipeline.maps.svbrdf import SvbrdfMaps


def varied_maps(h: int = 12, w: int = 16, seed: int = 0, tilt: float = 0.25,
                max_ratio: float = 40.0) -> SvbrdfMaps:
    """Tilted normals, rotating tangents, anisotropic α in [0.006, 0.5], coloured ρd and ρs."""
    rng = np.random.default_rng(seed)
    yy, xx = np.meshgrid(np.linspace(-1, 1, h), np.linspace(-1, 1, w), indexing="ij")
    n = tilt * np.stack([np.sin(2 * xx), 0.5 * np.cos(3 * yy), np.zeros_like(xx)], -1)
    n = n + np.array([0.0, 0.0, 1.0])
    n /= np.linalg.norm(n, axis=-1, keepdims=True)
    phi = 0.65 * np.pi * (xx + 1) + 0.3 * yy
    t = np.stack([np.cos(phi), np.sin(phi), np.zeros_like(phi)], -1)
    t -= np.sum(t * n, -1, keepdims=True) * n
    t /= np.linalg.norm(t, axis=-1, keepdims=True)
    ax = np.exp(rng.uniform(np.log(0.006), np.log(0.5), (h, w)))
    ay = np.clip(np.exp(rng.uniform(np.log(0.006), np.log(0.5), (h, w))), ax / max_ratio, ax * max_ratio)
    rd = rng.uniform(0.0, 1.0, (h, w, 3))
    rs = rng.uniform(0.0, 1.0, (h, w, 3))
    f32 = np.float32
    return SvbrdfMaps(n.astype(f32), t.astype(f32), ax.astype(f32), ay.astype(f32), rd.astype(f32),
                      rs.astype(f32), (-40.0, -30.0, 40.0, 30.0),
                      metadata={"source": {"kind": "test fixture", "seed": seed}})


def flat_isotropic_grey(maps: SvbrdfMaps) -> SvbrdfMaps:
    """The material every target represents best: flat, isotropic, grey specular."""
    h, w = maps.shape
    return replace(maps, normal=np.tile(np.float32([0, 0, 1]), (h, w, 1)),
                   tangent=np.tile(np.float32([1, 0, 0]), (h, w, 1)), alpha_y=maps.alpha_x.copy(),
                   rho_s=np.repeat(maps.rho_s[..., :1], 3, axis=-1))
