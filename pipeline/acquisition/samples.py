"""Built-in synthetic samples with known ground truth, and calibration targets.

Every sample is an ``SvbrdfMaps`` over the 120 x 120 mm sample region (extent
(-60, -60, 60, 60) mm) with roughness in [0.006, 0.5] and albedos in [0, 1], so the
virtual camera can photograph it and reconstructions can be scored against it.
The calibration targets ("colorchecker", "diffuse-patch") are Lambertian (ρs = 0).
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from pipeline.errors import LumistageError
from pipeline.maps.svbrdf import SvbrdfMaps, load_maps
from pipeline.physics.brdf import ALPHA_MAX, ALPHA_MIN
from pipeline.physics.colorchecker import CARD_ALBEDO, CHART_SIZES, ChartPose, chart_albedo, reference_linear

EXTENT_MM = (-60.0, -60.0, 60.0, 60.0)
SAMPLE_NAMES = ("brushed-metal", "glossy-checker", "leather", "woven-fabric")
TARGET_NAMES = ("colorchecker", "colorchecker-mini", "colorchecker-passport", "diffuse-patch")
DIFFUSE_PATCH_ALBEDO = 0.8

# The ColorChecker's reference colours and chart sizes live in pipeline.physics.colorchecker.
# "colorchecker" is the chart Lumistage always rendered (16 mm patches, 18 mm pitch, centred,
# on a card covering the sample); "colorchecker-mini" and "colorchecker-passport" are those
# charts on a grey table, and any of them takes a pose: "colorchecker-mini@ANGLE,X,Y".
LEGACY_CHART = CHART_SIZES["lumistage"]
CHECKER_ROWS, CHECKER_COLS = 4, 6
CHECKER_PITCH_MM = LEGACY_CHART.pitch_mm
CHECKER_PATCH_MM = LEGACY_CHART.patch_mm
CHART_TARGETS = {"colorchecker": "lumistage", "colorchecker-mini": "mini",
                 "colorchecker-passport": "passport"}  # target name -> chart size
TABLE_ALBEDO = 0.18  # what a chart lies on (a grey card): the black card border stands out


def colorchecker_reference() -> np.ndarray:
    """(24, 3) linear-sRGB albedos of the ColorChecker patches."""
    return reference_linear()


def colorchecker_patch_centers() -> np.ndarray:
    """(24, 2) patch centres of the "colorchecker" target on the sample plane, mm, in patch order."""
    return LEGACY_CHART.patch_centers()


def _grid(resolution: int) -> tuple[np.ndarray, np.ndarray]:
    x0, y0, x1, y1 = EXTENT_MM
    xs = x0 + (np.arange(resolution) + 0.5) * (x1 - x0) / resolution
    ys = y1 - (np.arange(resolution) + 0.5) * (y1 - y0) / resolution
    return np.meshgrid(xs, ys)


def _smooth_noise(shape: tuple[int, int], cells: int, seed: int) -> np.ndarray:
    """Band-limited noise in [-1, 1]: a coarse random grid upsampled bicubically."""
    import cv2

    rng = np.random.default_rng(seed)
    coarse = rng.uniform(-1.0, 1.0, (cells, cells)).astype(np.float32)
    return cv2.resize(coarse, (shape[1], shape[0]), interpolation=cv2.INTER_CUBIC).astype(float)


def _orthonormal_tangent(normal: np.ndarray, tangent: np.ndarray) -> np.ndarray:
    t = tangent - np.sum(tangent * normal, axis=-1, keepdims=True) * normal
    return t / np.linalg.norm(t, axis=-1, keepdims=True)


def _normals_from_height(height: np.ndarray, texel_mm: float) -> np.ndarray:
    gy, gx = np.gradient(height, texel_mm)
    # image rows grow towards -y, so d/dy = -d/drow
    n = np.stack([-gx, gy, np.ones_like(height)], axis=-1)
    return n / np.linalg.norm(n, axis=-1, keepdims=True)


def _maps(name: str, normal: np.ndarray, tangent: np.ndarray, ax: np.ndarray, ay: np.ndarray,
          rho_d: np.ndarray, rho_s: np.ndarray) -> SvbrdfMaps:
    tangent = _orthonormal_tangent(normal, tangent)
    maps = SvbrdfMaps(
        normal=normal.astype(np.float32), tangent=tangent.astype(np.float32),
        alpha_x=np.clip(ax, ALPHA_MIN, ALPHA_MAX).astype(np.float32),
        alpha_y=np.clip(ay, ALPHA_MIN, ALPHA_MAX).astype(np.float32),
        rho_d=np.clip(rho_d, 0, 1).astype(np.float32), rho_s=np.clip(rho_s, 0, 1).astype(np.float32),
        extent_mm=EXTENT_MM, metadata={"sample": name, "source": "lumistage built-in sample"})
    maps.validate(name)
    return maps


def _flat(shape: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    normal = np.zeros((*shape, 3))
    normal[..., 2] = 1
    tangent = np.zeros((*shape, 3))
    tangent[..., 0] = 1
    return normal, tangent


def _rgb(shape: tuple[int, int], value: tuple[float, float, float]) -> np.ndarray:
    return np.broadcast_to(np.asarray(value, dtype=float), (*shape, 3)).copy()


def brushed_metal(resolution: int) -> SvbrdfMaps:
    """A disc (radius 50 mm) brushed in circles: grooves run along the circumference."""
    gx, gy = _grid(resolution)
    shape = gx.shape
    r = np.hypot(gx, gy)
    disc = r <= 50.0
    normal, tangent = _flat(shape)
    circ = np.stack([-gy, gx, np.zeros_like(gx)], axis=-1) / np.maximum(r, 1e-6)[..., None]
    tangent[disc] = circ[disc]
    ax = np.where(disc, 0.03, 0.3)
    ay = np.where(disc, 0.22, 0.3)
    rho_d = np.where(disc[..., None], _rgb(shape, (0.03, 0.03, 0.03)), _rgb(shape, (0.08, 0.08, 0.09)))
    rho_s = np.where(disc[..., None], _rgb(shape, (0.95, 0.9, 0.85)), _rgb(shape, (0.05, 0.05, 0.05)))
    return _maps("brushed-metal", normal, tangent, ax, ay, rho_d, rho_s)


def glossy_checker(resolution: int) -> SvbrdfMaps:
    """Glossy paint in a checker of 15 mm squares: red and cream, two roughnesses."""
    gx, gy = _grid(resolution)
    shape = gx.shape
    odd = ((np.floor((gx + 60) / 15) + np.floor((gy + 60) / 15)) % 2).astype(bool)
    normal, tangent = _flat(shape)
    ax = np.where(odd, 0.06, 0.15)
    rho_d = np.where(odd[..., None], _rgb(shape, (0.62, 0.08, 0.06)), _rgb(shape, (0.78, 0.72, 0.55)))
    rho_s = np.where(odd[..., None], _rgb(shape, (0.6, 0.6, 0.6)), _rgb(shape, (0.35, 0.35, 0.35)))
    return _maps("glossy-checker", normal, tangent, ax, ax.copy(), rho_d, rho_s)


def leather(resolution: int) -> SvbrdfMaps:
    """Brown, mostly diffuse, with bumps (normals from a smooth random height field)."""
    gx, _ = _grid(resolution)
    shape = gx.shape
    texel = 120.0 / resolution
    height = 0.35 * _smooth_noise(shape, 24, seed=11) + 0.12 * _smooth_noise(shape, 60, seed=12)
    normal = _normals_from_height(height, texel)
    _, tangent = _flat(shape)
    shade = 1.0 + 0.15 * _smooth_noise(shape, 16, seed=13)
    rho_d = _rgb(shape, (0.36, 0.2, 0.1)) * shade[..., None]
    rho_s = _rgb(shape, (0.08, 0.08, 0.08))
    ax = 0.35 + 0.05 * _smooth_noise(shape, 20, seed=14)
    return _maps("leather", normal, tangent, ax, ax.copy(), rho_d, rho_s)


def woven_fabric(resolution: int) -> SvbrdfMaps:
    """A plain weave of 4 mm cells: warp threads along x and weft along y, alternating."""
    gx, gy = _grid(resolution)
    shape = gx.shape
    cell = 4.0
    u = (gx + 60) / cell
    v = (gy + 60) / cell
    warp = ((np.floor(u) + np.floor(v)) % 2).astype(bool)
    tangent = np.zeros((*shape, 3))
    tangent[..., 0] = np.where(warp, 1.0, 0.0)
    tangent[..., 1] = np.where(warp, 0.0, 1.0)
    # a thread is a cylinder: the normal tilts across it (up to ~25 degrees)
    across = np.where(warp, (v % 1) - 0.5, (u % 1) - 0.5) * 2 * 0.45
    normal = np.zeros((*shape, 3))
    normal[..., 1] = np.where(warp, across, 0.0)
    normal[..., 0] = np.where(warp, 0.0, across)
    normal[..., 2] = 1.0
    normal /= np.linalg.norm(normal, axis=-1, keepdims=True)
    rho_d = np.where(warp[..., None], _rgb(shape, (0.12, 0.2, 0.5)), _rgb(shape, (0.5, 0.45, 0.2)))
    rho_s = _rgb(shape, (0.3, 0.3, 0.3))
    return _maps("woven-fabric", normal, tangent, np.full(shape, 0.12), np.full(shape, 0.4), rho_d, rho_s)


def colorchecker(resolution: int, chart: str = "lumistage", pose: ChartPose | None = None) -> SvbrdfMaps:
    """A 24-patch ColorChecker (Lambertian) of size ``chart`` (pipeline.physics.colorchecker),
    lying at ``pose`` on the sample plane."""
    gx, gy = _grid(resolution)
    shape = gx.shape
    normal, tangent = _flat(shape)
    size = CHART_SIZES[chart]
    background = CARD_ALBEDO if chart == "lumistage" else TABLE_ALBEDO
    rho_d = chart_albedo(size, pose or ChartPose(), gx, gy, background)
    zeros = np.zeros(shape)
    name = next((k for k, v in CHART_TARGETS.items() if v == chart), f"colorchecker-{chart}")
    return _maps(name, normal, tangent, zeros + 0.5, zeros + 0.5, rho_d, np.zeros((*shape, 3)))


def diffuse_patch(resolution: int) -> SvbrdfMaps:
    """A uniform Lambertian patch of albedo 0.8 over the whole region (albedo and LED calibration)."""
    gx, _ = _grid(resolution)
    shape = gx.shape
    normal, tangent = _flat(shape)
    zeros = np.zeros(shape)
    return _maps("diffuse-patch", normal, tangent, zeros + 0.5, zeros + 0.5,
                 _rgb(shape, (DIFFUSE_PATCH_ALBEDO,) * 3), np.zeros((*shape, 3)))


_BUILDERS: dict[str, Callable[[int], SvbrdfMaps]] = {
    "brushed-metal": brushed_metal, "glossy-checker": glossy_checker, "leather": leather,
    "woven-fabric": woven_fabric, "diffuse-patch": diffuse_patch,
    **{name: (lambda res, c=chart: colorchecker(res, c)) for name, chart in CHART_TARGETS.items()},
}


def split_pose(name: str) -> tuple[str, ChartPose | None]:
    """'colorchecker-mini@30,5,-8' -> ('colorchecker-mini', its pose); other names unchanged."""
    base, at, pose = name.partition("@")
    if not at:
        return name, None
    if base not in CHART_TARGETS:
        raise LumistageError(f"{name!r}: only a ColorChecker takes a pose (@ANGLE,X,Y); "
                             f"charts: {', '.join(CHART_TARGETS)}")
    return base, ChartPose.parse(pose)


TEXEL_PER_PIXEL_FOOTPRINT = 1.5  # a texel this many times the binned pixel's longer footprint
MAX_VIRTUAL_TEXELS = 256


def texels_seen_by(camera: Any, binning: int) -> int:
    """Texels across the sample for a virtual capture by ``camera`` (an acquisition.geometry
    PinholeCamera, or a rig's Camera) at ``binning``: each texel 1.5 x the binned pixel's longer
    footprint on the sample plane at its centre, so every texel of the reconstruction holds a
    camera pixel and the maps come out dense (24 on mini at binning 4; 64 on kang2018 at 16)."""
    from pipeline.acquisition.geometry import PinholeCamera

    cam = camera if isinstance(camera, PinholeCamera) else PinholeCamera.from_rig(camera)
    centre = cam.center
    distance = float(np.linalg.norm(centre))
    # a pixel's footprint on the plane z = 0, stretched by the view's slant along y
    slant = distance / max(abs(float(centre[2])), 1e-6)
    footprint_mm = distance / float(cam.K[0, 0]) * slant * max(1, binning)
    width_mm = EXTENT_MM[2] - EXTENT_MM[0]
    texels = int(width_mm // (TEXEL_PER_PIXEL_FOOTPRINT * footprint_mm))
    return max(8, min(MAX_VIRTUAL_TEXELS, texels))


def is_builtin(name: str) -> bool:
    return name.partition("@")[0] in _BUILDERS


def builtin_sample(name: str, resolution: int = 256) -> SvbrdfMaps:
    """A built-in sample (or calibration target) as maps of ``resolution`` x ``resolution`` texels;
    a ColorChecker may be given a pose on the sample plane ('colorchecker-mini@30,5,-8')."""
    base, pose = split_pose(name) if "@" in name else (name, None)
    if base not in _BUILDERS:
        raise LumistageError(f"no built-in sample {name!r} (samples: {', '.join(_BUILDERS)}; "
                             "or give a maps folder)")
    if not 8 <= resolution <= 4096:
        raise LumistageError(f"sample resolution {resolution} is out of range (8 .. 4096)")
    if pose is not None:
        maps = colorchecker(resolution, CHART_TARGETS[base], pose)
        maps.metadata = {**maps.metadata, "sample": name}  # the pose is part of what was photographed
        return maps
    return _BUILDERS[base](resolution)


def load_sample(name_or_folder: str | Path, resolution: int = 256) -> SvbrdfMaps:
    """A built-in sample by name, or an SVBRDF maps folder (pipeline.maps.svbrdf format)."""
    text = str(name_or_folder)
    if is_builtin(text):
        return builtin_sample(text, resolution)
    path = Path(text)
    if not path.exists():
        raise LumistageError(f"{text}: neither a built-in sample ({', '.join(_BUILDERS)}) nor a maps folder")
    maps = load_maps(path)
    maps.metadata = {**maps.metadata, "sample": str(path)}
    return maps
