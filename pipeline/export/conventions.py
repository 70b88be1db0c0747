"""The mapping from Lumistage's GGX parameters to artists' material parameters, and back.

Lumistage's BRDF (docs/maps.md) is f = ρd/π + ρs D F G / (4 cos_i cos_o) with anisotropic
GGX α (not squared) along the tangent t (αx) and along b = n × t (αy), Schlick F0 = 0.04.

* glTF 2.0 metal-rough with KHR_materials_anisotropy: roughness r is defined by α = r²;
  the extension raises α along its direction to mix(r², 1, s²) and keeps r² across it. So
  r = sqrt(min α), s = sqrt((max α - min α) / (1 - min α)) and the direction is the axis of
  the larger α. ρs goes to KHR_materials_specular: specular k = min(max ρs, 1) scales F0 and
  F90, specularColor c = ρs / k colours F0 (F0 = min(0.04 c, 1) k = 0.04 ρs).
* MaterialX standard_surface: roughness_anisotropy gives αx = r² / sqrt(1 - a),
  αy = r² sqrt(1 - a), so r = (αmax αmin)^(1/4), a = 1 - αmin / αmax (clamped there to 0.98),
  and specular_rotation (a fraction of 360°) turns the geometric tangent onto the axis of the
  larger α. MaterialX's rotate3d (every code generator: v c + (v × axis) s) turns *clockwise*
  seen from the normal's tip, so the rotation is -φ / 2π for an axis at azimuth φ.

Every function is pure numpy over (H, W) or (H, W, 3) arrays so exporters and importers
share one definition (and the round-trip tests exercise both directions).
"""

from __future__ import annotations

import numpy as np

F0_DIELECTRIC = 0.04  # Schlick F0 of Lumistage's BRDF, also glTF's default (IOR 1.5)
MTLX_ANISOTROPY_MAX = 0.98  # MaterialX clamps specular_anisotropy here (mx_roughness_anisotropy)
_EPS = 1e-12


def linear_to_srgb(x: np.ndarray) -> np.ndarray:
    """IEC 61966-2-1 sRGB transfer function of linear values clipped to [0, 1]."""
    x = np.clip(np.asarray(x, dtype=np.float64), 0.0, 1.0)
    return np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.power(x, 1 / 2.4) - 0.055)


def srgb_to_linear(s: np.ndarray) -> np.ndarray:
    """Inverse of :func:`linear_to_srgb` for encoded values in [0, 1]."""
    s = np.clip(np.asarray(s, dtype=np.float64), 0.0, 1.0)
    return np.where(s <= 0.04045, s / 12.92, np.power((s + 0.055) / 1.055, 2.4))


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.maximum(np.linalg.norm(v, axis=-1, keepdims=True), _EPS)


def bitangent(normal: np.ndarray, tangent: np.ndarray) -> np.ndarray:
    """b = n × t with t re-orthogonalised against n, as pipeline.physics.brdf.local_frame does."""
    n = _unit(normal)
    t = _unit(tangent - np.sum(tangent * n, axis=-1, keepdims=True) * n)
    return np.cross(n, t)


def major_axis(normal: np.ndarray, tangent: np.ndarray, alpha_x: np.ndarray, alpha_y: np.ndarray
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(direction of the larger α as a world vector, α along it, α across it)."""
    n = _unit(normal)
    t = _unit(tangent - np.sum(tangent * n, axis=-1, keepdims=True) * n)
    b = np.cross(n, t)
    x_major = (alpha_x >= alpha_y)[..., None]
    axis = np.where(x_major, t, b)
    return axis, np.maximum(alpha_x, alpha_y), np.minimum(alpha_x, alpha_y)


def axis_angle(axis: np.ndarray) -> np.ndarray:
    """Azimuth φ in [0, π) of an axis (sign irrelevant) in the mesh tangent plane (x, y)."""
    phi = np.arctan2(axis[..., 1], axis[..., 0])
    return np.mod(phi, np.pi)


def axis_from_angle(phi: np.ndarray, normal: np.ndarray) -> np.ndarray:
    """The unit vector ⟂ normal whose azimuth in the (x, y) plane is φ (inverse of axis_angle).

    It is the intersection of the tangent plane with the vertical plane at azimuth φ:
    (cos φ, sin φ, z) with z = -(nx cos φ + ny sin φ) / nz.
    """
    n = _unit(normal)
    c, s = np.cos(phi), np.sin(phi)
    z = -(n[..., 0] * c + n[..., 1] * s) / np.maximum(n[..., 2], 1e-6)
    return _unit(np.stack([c, s, z], axis=-1))


# ---- glTF 2.0 + KHR_materials_anisotropy + KHR_materials_specular ---------------------------

def gltf_roughness_anisotropy(alpha_major: np.ndarray, alpha_minor: np.ndarray
                              ) -> tuple[np.ndarray, np.ndarray]:
    """(roughness r, anisotropy strength s) with r² = α across, mix(r², 1, s²) = α along."""
    a_min = np.clip(alpha_minor, 0.0, 1.0)
    a_max = np.clip(alpha_major, a_min, 1.0)
    r = np.sqrt(a_min)
    s = np.sqrt(np.clip((a_max - a_min) / np.maximum(1.0 - a_min, _EPS), 0.0, 1.0))
    return r, s


def gltf_alphas(roughness: np.ndarray, strength: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Inverse: (α along the anisotropy direction, α across it), the extension's own formula."""
    a_b = np.asarray(roughness, dtype=np.float64) ** 2
    s2 = np.asarray(strength, dtype=np.float64) ** 2
    return a_b * (1.0 - s2) + s2, a_b


def gltf_specular(rho_s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(specular k (H, W) in [0, 1], F0 colour c (H, W, 3) ≥ 0) with k c = ρs.

    KHR_materials_specular: F0 = min(0.04 c, 1) k, F90 = k. So F0 matches Lumistage's
    0.04 ρs exactly for ρs up to 25 (c may exceed 1: the file carries it as
    specularColorFactor times the texture); F90 is k = min(max ρs, 1) instead of ρs per channel.
    """
    rs = np.clip(np.asarray(rho_s, dtype=np.float64), 0.0, 1.0 / F0_DIELECTRIC)
    k = np.minimum(np.max(rs, axis=-1), 1.0)
    c = np.where(k[..., None] > _EPS, rs / np.maximum(k[..., None], _EPS), 1.0)
    return k, c


# ---- MaterialX standard_surface ----------------------------------------------------------------

def mtlx_roughness_anisotropy(alpha_major: np.ndarray, alpha_minor: np.ndarray
                              ) -> tuple[np.ndarray, np.ndarray]:
    """(specular_roughness, specular_anisotropy) that mx_roughness_anisotropy maps to the αs."""
    a_min = np.maximum(alpha_minor, _EPS)
    a_max = np.maximum(alpha_major, a_min)
    r = np.power(a_max * a_min, 0.25)
    aniso = 1.0 - a_min / a_max
    return r, aniso


def mtlx_alphas(roughness: np.ndarray, anisotropy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """MaterialX's own formula (mx_roughness_anisotropy): (α along the rotated tangent, α across)."""
    r2 = np.clip(np.asarray(roughness, dtype=np.float64) ** 2, 1e-7, 1.0)
    aspect = np.sqrt(1.0 - np.clip(anisotropy, 0.0, MTLX_ANISOTROPY_MAX))
    aniso_on = np.asarray(anisotropy) > 0
    return np.where(aniso_on, np.minimum(r2 / aspect, 1.0), r2), np.where(aniso_on, r2 * aspect, r2)


def mtlx_rotation(axis: np.ndarray) -> np.ndarray:
    """specular_rotation in [0, 0.5) that turns +x onto the axis (clockwise about +z, see above)."""
    return np.mod(-axis_angle(axis), np.pi) / (2 * np.pi)


def mtlx_axis_angle(rotation: np.ndarray) -> np.ndarray:
    """Inverse of :func:`mtlx_rotation`: the azimuth of the rotated tangent."""
    return -2 * np.pi * np.asarray(rotation, dtype=np.float64)
