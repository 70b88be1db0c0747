"""Relighting: an SVBRDF maps folder rendered under a novel point or disk light and view.

Every light is a set of emitter points (position, power, optional emitter normal). The
radiance a texel sends towards the view point is the same sum the lumitexel renderer
evaluates for a rig (Eq. 1, 4 of Kang et al. 2018):

    L = sum_k E_k f(ωi', ωo') max(0, n·ωi) Ψ_k / r_k²,   Ψ_k = max(0, -n_k·ωi) or 1

so a point light at an LED's position, with that LED's power and normal, gives exactly
that LED's lumitexel entry. Units are therefore "lumitexel units": with the built-in
rigs a white Lambertian texel under one nominal LED reads about 1. The image is in
texel space: pixel (r, c) is texel (r, c) of the maps (docs/rendering.md).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import torch

from pipeline.errors import LumistageError
from pipeline.maps.svbrdf import SvbrdfMaps
from pipeline.physics.brdf import diffuse_lobe, local_frame, specular_lobe, to_local

DISK_RINGS = 4  # rings of the stratified disk pattern
DISK_BASE = 4  # ring k holds DISK_BASE * (2k + 1) points: equal area per point
DEFAULT_CHUNK_TEXELS = 1 << 15


@dataclass(frozen=True)
class LightPoints:
    """Emitter points of a light: positions (K, 3) mm, powers (K,), normals (K, 3) or None."""

    positions: np.ndarray
    powers: np.ndarray
    normals: np.ndarray | None  # None: isotropic emitters (no cos θ_l factor)


def _vec3(value: object, what: str) -> np.ndarray:
    v = np.asarray(value, dtype=np.float64).reshape(-1)
    if v.shape != (3,) or not np.all(np.isfinite(v)):
        raise LumistageError(f"{what} must be three finite numbers, got {value!r}")
    return v


def default_power(position: np.ndarray) -> float:
    """The power that makes a white Lambertian texel at the sample centre read 1.

    With normal +z at the origin and an isotropic light at x: L = E (1/π) cos_i / r²,
    cos_i = x_z / r, so E = π r³ / x_z. For a light below the plane there is no such
    power; the distance alone is used then.
    """
    p = _vec3(position, "light position")
    r = float(np.linalg.norm(p))
    return math.pi * r**3 / p[2] if p[2] > 1e-9 else math.pi * r * r


@dataclass(frozen=True)
class PointLight:
    """An ideal point light. With ``normal`` it is a small planar emitter like a rig LED."""

    position: tuple[float, float, float]
    power: float | None = None  # None: default_power(position)
    normal: tuple[float, float, float] | None = None

    def points(self) -> LightPoints:
        pos = _vec3(self.position, "point light position")
        power = default_power(pos) if self.power is None else float(self.power)
        if not math.isfinite(power) or power < 0:
            raise LumistageError(f"point light power must be >= 0, got {self.power!r}")
        normals = None
        if self.normal is not None:
            n = _vec3(self.normal, "point light normal")
            normals = (n / np.linalg.norm(n))[None]
        return LightPoints(pos[None], np.array([power]), normals)


def disk_offsets(rings: int = DISK_RINGS, base: int = DISK_BASE) -> np.ndarray:
    """Fixed stratified points on the unit disk (K, 2): equal-area rings, equal-area cells.

    Ring k spans radii k/R..(k+1)/R, so its area is proportional to 2k+1; it holds
    base*(2k+1) points at the radius that halves each cell's area, every other ring
    rotated by half a cell. Every point stands for the same area of the disk.
    """
    pts = []
    for k in range(rings):
        m = base * (2 * k + 1)
        rad = math.sqrt((k * k + (k + 1) ** 2) / 2) / rings
        phase = 0.5 * (k % 2)
        ang = (np.arange(m) + 0.5 + phase) * 2 * math.pi / m
        pts.append(np.stack([rad * np.cos(ang), rad * np.sin(ang)], axis=-1))
    return np.concatenate(pts)


def _perpendicular(n: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    helper = np.array([1.0, 0.0, 0.0]) if abs(n[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    u = np.cross(n, helper)
    u /= np.linalg.norm(u)
    return u, np.cross(n, u)


@dataclass(frozen=True)
class DiskLight:
    """A Lambertian disk emitter of total ``power``, facing the sample centre by default."""

    center: tuple[float, float, float]
    radius: float
    power: float | None = None  # None: default_power(center)
    normal: tuple[float, float, float] | None = None  # None: towards the origin
    offsets: np.ndarray = field(default_factory=disk_offsets, compare=False, repr=False)

    def resolved_normal(self) -> np.ndarray:
        c = _vec3(self.center, "disk light centre")
        n = -c if self.normal is None else _vec3(self.normal, "disk light normal")
        norm = np.linalg.norm(n)
        if norm < 1e-12:
            raise LumistageError("disk light normal is undefined (centre at the origin): give one")
        return n / norm

    def points(self) -> LightPoints:
        c = _vec3(self.center, "disk light centre")
        if not (math.isfinite(self.radius) and self.radius > 0):
            raise LumistageError(f"disk light radius must be > 0 mm, got {self.radius!r}")
        power = default_power(c) if self.power is None else float(self.power)
        if not math.isfinite(power) or power < 0:
            raise LumistageError(f"disk light power must be >= 0, got {self.power!r}")
        n = self.resolved_normal()
        u, v = _perpendicular(n)
        off = self.offsets * self.radius
        pos = c[None] + off[:, :1] * u[None] + off[:, 1:2] * v[None]
        k = pos.shape[0]
        return LightPoints(pos, np.full(k, power / k), np.broadcast_to(n, (k, 3)).copy())


Light = PointLight | DiskLight


def shade_points(
    position: torch.Tensor,
    normal: torch.Tensor,
    tangent: torch.Tensor,
    rho_d: torch.Tensor,
    rho_s: torch.Tensor,
    alpha_x: torch.Tensor,
    alpha_y: torch.Tensor,
    light: LightPoints,
    view_position: torch.Tensor,
) -> torch.Tensor:
    """RGB radiance (N, 3) towards ``view_position`` of N points under the light's emitters."""
    dt, dev = position.dtype, position.device
    lp = torch.as_tensor(light.positions, dtype=dt, device=dev)
    le = torch.as_tensor(light.powers, dtype=dt, device=dev)
    frame = local_frame(normal, tangent)  # (N, 3, 3)
    v = view_position.reshape(1, 3) - position
    wo = to_local(frame, v / torch.linalg.vector_norm(v, dim=-1, keepdim=True)).unsqueeze(1)
    d = lp.unsqueeze(0) - position.unsqueeze(1)  # (N, K, 3)
    r2 = torch.sum(d * d, dim=-1)
    wi_world = d * torch.rsqrt(r2).unsqueeze(-1)
    wi = torch.einsum("nij,nkj->nki", frame, wi_world)
    g = le.unsqueeze(0) * torch.clamp(wi[..., 2], min=0) / r2
    if light.normals is not None:
        ln = torch.as_tensor(light.normals, dtype=dt, device=dev)
        g = g * torch.clamp(-torch.sum(wi_world * ln.unsqueeze(0), dim=-1), min=0)
    diffuse = torch.sum(g * diffuse_lobe(wi, wo), dim=1)
    specular = torch.sum(g * specular_lobe(wi, wo, alpha_x.unsqueeze(1), alpha_y.unsqueeze(1)), dim=1)
    return rho_d * diffuse.unsqueeze(-1) + rho_s * specular.unsqueeze(-1)


def check_render_memory(w: int, h: int, emitters: int, chunk_texels: int, where: str) -> None:
    """Refuse a render of ``w`` x ``h`` texels beyond the memory budget (pipeline.memory_budget)."""
    from pipeline.memory_budget import check_memory, render_estimate

    check_memory(render_estimate(w * h, emitters, max(1, chunk_texels)), f"render of {w:,} x {h:,} texels "
                 f"({where})", "render smaller maps: the image has a pixel per texel")


def render_maps(
    maps: SvbrdfMaps,
    light: Light,
    view_position: tuple[float, float, float] | np.ndarray,
    device: str = "cpu",
    dtype: torch.dtype = torch.float32,
    chunk_texels: int = DEFAULT_CHUNK_TEXELS,
) -> np.ndarray:
    """(H, W, 3) float32 linear radiance per texel; texels outside ``maps.mask`` are 0."""
    maps.validate()
    view = _vec3(view_position, "view position")
    pts = light.points()
    h, w = maps.shape
    check_render_memory(w, h, pts.powers.size, chunk_texels, "maps")
    flat = maps.flat()
    out = np.zeros((h * w, 3), dtype=np.float32)
    keep = np.arange(h * w) if maps.mask is None else np.flatnonzero(maps.mask.reshape(-1))
    view_t = torch.as_tensor(view, dtype=dtype, device=device)

    def t(name: str, idx: np.ndarray) -> torch.Tensor:
        return torch.as_tensor(np.asarray(flat[name][idx], dtype=np.float64), device=device).to(dtype)

    with torch.no_grad():
        for s in range(0, keep.size, max(1, chunk_texels)):
            idx = keep[s:s + chunk_texels]
            rad = shade_points(t("position", idx), t("normal", idx), t("tangent", idx), t("rho_d", idx),
                               t("rho_s", idx), t("alpha_x", idx), t("alpha_y", idx), pts, view_t)
            out[idx] = rad.to("cpu", torch.float32).numpy()
    return out.reshape(h, w, 3)


def parse_light(text: str) -> Light:
    """``point:X,Y,Z[,POWER]`` or ``disk:X,Y,Z,RADIUS[,POWER]`` (mm; power in lumitexel units)."""
    kind, _, rest = text.partition(":")
    try:
        values = [float(v) for v in rest.split(",")] if rest else []
    except ValueError:
        raise LumistageError(f"--light {text!r}: values must be numbers") from None
    kind = kind.strip().lower()
    if kind == "point" and len(values) in (3, 4):
        return PointLight(tuple(values[:3]), values[3] if len(values) == 4 else None)  # type: ignore[arg-type]
    if kind == "disk" and len(values) in (4, 5):
        return DiskLight(tuple(values[:3]), values[3], values[4] if len(values) == 5 else None)  # type: ignore[arg-type]
    raise LumistageError(f"--light {text!r}: expected point:X,Y,Z[,POWER] or disk:X,Y,Z,RADIUS[,POWER]")


def parse_vec3(text: str, what: str) -> tuple[float, float, float]:
    try:
        values = [float(v) for v in text.split(",")]
    except ValueError:
        raise LumistageError(f"{what} {text!r}: expected X,Y,Z in mm") from None
    if len(values) != 3:
        raise LumistageError(f"{what} {text!r}: expected X,Y,Z in mm")
    return values[0], values[1], values[2]


def linear_to_srgb(x: np.ndarray) -> np.ndarray:
    """IEC 61966-2-1 sRGB encoding of linear values clipped to [0, 1]."""
    x = np.clip(x, 0.0, 1.0)
    return np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.power(x, 1 / 2.4) - 0.055)


MAX_EXPOSURE_STOPS = 64.0  # 2**64 brightens anything that is not black; beyond, 2.0**x overflows


def check_exposure(stops: float, what: str = "exposure") -> float:
    """An exposure in stops: finite and within ±MAX_EXPOSURE_STOPS (NaN would make the image NaN)."""
    try:
        value = float(stops)
    except (TypeError, ValueError):
        raise LumistageError(f"{what} must be a number of stops, got {stops!r}") from None
    if not abs(value) <= MAX_EXPOSURE_STOPS:
        raise LumistageError(f"{what} must be a finite number of stops in [-{MAX_EXPOSURE_STOPS:g}, "
                             f"{MAX_EXPOSURE_STOPS:g}], got {stops!r}")
    return value


def display_image(radiance: np.ndarray, exposure_stops: float = 0.0) -> np.ndarray:
    """uint8 sRGB preview: radiance x 2**exposure, clipped to [0, 1], sRGB encoded."""
    scale = 2.0 ** check_exposure(exposure_stops)
    # float64: a bright float32 texel times 2**64 would overflow (and warn) before the clip
    return np.round(linear_to_srgb(np.asarray(radiance, np.float64) * scale) * 255).astype(np.uint8)
