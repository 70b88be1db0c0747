"""Built-in synthetic samples with known ground truth, and calibration targets.

Every sample is an ``SvbrdfMaps`` over the 120 x 120 mm sample region (extent
(-60, -60, 60, 60) mm) with roughness in [0.006, 0.5] and albedos in [0, 1], so the
virtual camera can photograph it and reconstructions can be scored against it.
The calibration targets ("colorchecker", "diffuse-patch") are Lambertian (ρs = 0).
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import numpy as np

from pipeline.errors import LumistageError
from pipeline.maps.svbrdf import SvbrdfMaps, load_maps
from pipeline.physics.brdf import ALPHA_MAX, ALPHA_MIN

EXTENT_MM = (-60.0, -60.0, 60.0, 60.0)
SAMPLE_NAMES = ("brushed-metal", "glossy-checker", "leather", "woven-fabric")
TARGET_NAMES = ("colorchecker", "diffuse-patch")
DIFFUSE_PATCH_ALBEDO = 0.8

# The 24 patches of the X-Rite ColorChecker Classic as widely published 8-bit sRGB (D65)
# values, row by row from "dark skin" to "black" (docs/calibration.md lists the names).
COLORCHECKER_SRGB8 = np.array([
    [115, 82, 68], [194, 150, 130], [98, 122, 157], [87, 108, 67], [133, 128, 177], [103, 189, 170],
    [214, 126, 44], [80, 91, 166], [193, 90, 99], [94, 60, 108], [157, 188, 64], [224, 163, 46],
    [56, 61, 150], [70, 148, 73], [175, 54, 60], [231, 199, 31], [187, 86, 149], [8, 133, 161],
    [243, 243, 242], [200, 200, 200], [160, 160, 160], [122, 122, 121], [85, 85, 85], [52, 52, 52],
], dtype=float)
# Target layout on the sample plane: 4 rows x 6 columns of 16 mm patches at an 18 mm pitch,
# centred on the origin, row 0 at the back (+y), column 0 on the left (-x).
CHECKER_ROWS, CHECKER_COLS = 4, 6
CHECKER_PITCH_MM = 18.0
CHECKER_PATCH_MM = 16.0


def srgb_to_linear(v: np.ndarray) -> np.ndarray:
    v = np.asarray(v, dtype=float)
    return np.where(v <= 0.04045, v / 12.92, ((v + 0.055) / 1.055) ** 2.4)


def colorchecker_reference() -> np.ndarray:
    """(24, 3) linear-sRGB albedos of the ColorChecker patches."""
    return srgb_to_linear(COLORCHECKER_SRGB8 / 255.0)


def colorchecker_patch_centers() -> np.ndarray:
    """(24, 2) patch centres on the sample plane, mm, in patch order."""
    rows, cols = np.divmod(np.arange(CHECKER_ROWS * CHECKER_COLS), CHECKER_COLS)
    x = (cols - (CHECKER_COLS - 1) / 2) * CHECKER_PITCH_MM
    y = ((CHECKER_ROWS - 1) / 2 - rows) * CHECKER_PITCH_MM
    return np.stack([x, y], axis=-1)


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


def colorchecker(resolution: int) -> SvbrdfMaps:
    """The 24-patch ColorChecker (Lambertian) on a dark grey card, layout as documented."""
    gx, gy = _grid(resolution)
    shape = gx.shape
    normal, tangent = _flat(shape)
    rho_d = _rgb(shape, (0.03, 0.03, 0.03))
    ref = colorchecker_reference()
    half = CHECKER_PATCH_MM / 2
    for i, (cx, cy) in enumerate(colorchecker_patch_centers()):
        inside = (np.abs(gx - cx) <= half) & (np.abs(gy - cy) <= half)
        rho_d[inside] = ref[i]
    zeros = np.zeros(shape)
    return _maps("colorchecker", normal, tangent, zeros + 0.5, zeros + 0.5, rho_d, np.zeros((*shape, 3)))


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
    "woven-fabric": woven_fabric, "colorchecker": colorchecker, "diffuse-patch": diffuse_patch,
}


def builtin_sample(name: str, resolution: int = 256) -> SvbrdfMaps:
    """A built-in sample (or calibration target) as maps of ``resolution`` x ``resolution`` texels."""
    if name not in _BUILDERS:
        raise LumistageError(f"no built-in sample {name!r} (samples: {', '.join(_BUILDERS)}; "
                             "or give a maps folder)")
    if not 8 <= resolution <= 4096:
        raise LumistageError(f"sample resolution {resolution} is out of range (8 .. 4096)")
    return _BUILDERS[name](resolution)


def load_sample(name_or_folder: str | Path, resolution: int = 256) -> SvbrdfMaps:
    """A built-in sample by name, or an SVBRDF maps folder (pipeline.maps.svbrdf format)."""
    text = str(name_or_folder)
    if text in _BUILDERS:
        return builtin_sample(text, resolution)
    path = Path(text)
    if not path.exists():
        raise LumistageError(f"{text}: neither a built-in sample ({', '.join(_BUILDERS)}) nor a maps folder")
    maps = load_maps(path)
    maps.metadata = {**maps.metadata, "sample": str(path)}
    return maps
