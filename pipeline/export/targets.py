"""The BRDFs the export targets define, evaluated per texel, to measure what an export changes.

* ``shade_gltf``: glTF 2.0 Appendix B dielectric (metallic 0) with KHR_materials_specular and
  KHR_materials_anisotropy exactly as their specifications write it: anisotropic GGX D,
  height-correlated Smith V, fr = Schlick with f0 = min(0.04 c, 1), the lobe k fr D V and the
  diffuse weighted by 1 - k max(fr) (so F0 = f0 k, F90 = k).
* ``shade_mtlx_lobes``: the two lobes of a MaterialX standard_surface dielectric with no coat:
  the GGX specular with the exact dielectric Fresnel of IOR 1.5 times the tint (specular_color)
  and height-correlated Smith, plus the Lambertian base. Its layering (the base scaled by
  1 - directional albedo of the specular lobe) and its multiple-scattering compensation need
  MaterialX's albedo tables and are left out (docs/export.md says so).

Both take Lumistage maps whose (normal, tangent, αx, αy, ρd, ρs) are what the target file
encodes (the importers of gltf.py and materialx.py) and return (H, W, 3) radiance for point
lights, in the same units as pipeline.maps.render.render_maps.
"""

from __future__ import annotations

import math

import numpy as np

from pipeline.export.conventions import F0_DIELECTRIC, axis_angle, axis_from_angle, gltf_specular
from pipeline.maps.svbrdf import SvbrdfMaps

_EPS = 1e-12


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.maximum(np.linalg.norm(v, axis=-1, keepdims=True), _EPS)


def _dot(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.sum(a * b, axis=-1)


def _geometry(maps: SvbrdfMaps, light: np.ndarray, view: np.ndarray):
    p = maps.positions()
    d = light[None, None] - p
    r2 = np.sum(d * d, axis=-1)
    ell = d / np.sqrt(r2)[..., None]
    v = _unit(view[None, None] - p)
    return ell, v, _unit(ell + v), r2


def _aniso_ggx_dv(n, t, b, ell, v, h, a_t, a_b):
    """D · V (V = G / (4 cos_i cos_o), height-correlated) as KHR_materials_anisotropy writes it."""
    ndl = np.clip(_dot(n, ell), 0.0, 1.0)
    ndv = np.clip(_dot(n, v), 0.0, 1.0)
    ndh = np.clip(_dot(n, h), 0.0, 1.0)
    a2 = a_t * a_b
    f = np.stack([a_b * _dot(t, h), a_t * _dot(b, h), a2 * ndh], axis=-1)
    w2 = a2 / np.maximum(_dot(f, f), _EPS)
    d = a2 * w2 * w2 / math.pi
    ggx_v = ndl * np.linalg.norm(np.stack([a_t * _dot(t, v), a_b * _dot(b, v), ndv], axis=-1), axis=-1)
    ggx_l = ndv * np.linalg.norm(np.stack([a_t * _dot(t, ell), a_b * _dot(b, ell), ndl], axis=-1), axis=-1)
    vis = np.clip(0.5 / np.maximum(ggx_v + ggx_l, _EPS), 0.0, 1.0)
    return d * vis, ndl, ndv


def _frame(maps: SvbrdfMaps, geometric: bool) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Shading normal n and the anisotropy frame (T, B) a renderer builds from the file.

    ``geometric``: as the extension's (non-normative) sample code does, T = TBN (cos φ, sin φ, 0)
    with the quad's geometric TBN and B = cross(geometric normal, T), so T and B are not ⟂ to a
    normal-mapped n. Otherwise T is turned into the plane ⟂ n (the azimuth kept) and B = n × T,
    which is Lumistage's own frame.
    """
    n = _unit(np.asarray(maps.normal, dtype=np.float64))
    phi = axis_angle(np.asarray(maps.tangent, dtype=np.float64))
    if geometric:
        t = np.stack([np.cos(phi), np.sin(phi), np.zeros_like(phi)], axis=-1)
        return n, t, np.cross(np.array([0.0, 0.0, 1.0]), t)
    t = axis_from_angle(phi, n)
    return n, t, np.cross(n, t)


def shade_gltf(maps: SvbrdfMaps, light: np.ndarray, power: float, view: np.ndarray,
               geometric_frame: bool = False) -> np.ndarray:
    ell, v, h, r2 = _geometry(maps, np.asarray(light, float), np.asarray(view, float))
    n, t, b = _frame(maps, geometric_frame)
    a_t = np.asarray(maps.alpha_x, dtype=np.float64)
    a_b = np.asarray(maps.alpha_y, dtype=np.float64)
    dv, ndl, ndv = _aniso_ggx_dv(n, t, b, ell, v, h, a_t, a_b)
    k, colour = gltf_specular(maps.rho_s)
    f0 = np.minimum(F0_DIELECTRIC * colour, 1.0)
    w = (1.0 - np.abs(_dot(v, h))) ** 5
    fr = f0 + (1.0 - f0) * w[..., None]
    base = np.clip(np.asarray(maps.rho_d, dtype=np.float64), 0.0, 1.0)
    brdf = ((1.0 - k * np.max(fr, axis=-1))[..., None] * base / math.pi
            + k[..., None] * fr * dv[..., None])
    lit = (ndl > 0) & (ndv > 0)
    return (brdf * (power * ndl * lit / r2)[..., None]).astype(np.float32)


def dielectric_fresnel(cos_theta: np.ndarray, ior: float) -> np.ndarray:
    """Unpolarised Fresnel reflectance of a dielectric (Walter et al. 2007, Eq. 22)."""
    c = np.clip(np.abs(cos_theta), 0.0, 1.0)
    g = np.sqrt(np.maximum(ior * ior - 1.0 + c * c, 0.0))
    a = (g - c) / (g + c)
    bq = (c * (g + c) - 1.0) / (c * (g - c) + 1.0)
    return 0.5 * a * a * (1.0 + bq * bq)


def shade_mtlx_lobes(maps: SvbrdfMaps, light: np.ndarray, power: float, view: np.ndarray,
                     ior: float = 1.5, geometric_frame: bool = False) -> np.ndarray:
    ell, v, h, r2 = _geometry(maps, np.asarray(light, float), np.asarray(view, float))
    n, t, b = _frame(maps, geometric_frame)
    dv, ndl, ndv = _aniso_ggx_dv(n, t, b, ell, v, h, np.asarray(maps.alpha_x, float),
                                 np.asarray(maps.alpha_y, float))
    fres = dielectric_fresnel(_dot(v, h), ior)
    brdf = (np.asarray(maps.rho_d, float) / math.pi
            + np.asarray(maps.rho_s, float) * (fres * dv)[..., None])
    lit = (ndl > 0) & (ndv > 0)
    return (brdf * (power * ndl * lit / r2)[..., None]).astype(np.float32)
