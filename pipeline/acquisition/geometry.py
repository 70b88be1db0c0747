"""Pixel to sample-plane geometry with the OpenCV pinhole model.

A camera maps world points X (mm) to camera coordinates X_c = R X + t (x right, y down,
z forward), then to pixels u = K [x/z, y/z (distorted)], with integer pixel coordinates at
pixel centres (OpenCV). ``pixel_positions`` casts the ray of every pixel centre onto the
sample plane z = 0 and says which hits fall inside the sample region.

Images captured with binning or at another resolution than the calibration use the same
camera rescaled: new pixel i covers old pixels [s i, s (i + 1)), so
``f' = f / s`` and ``c' = (c + 0.5) / s - 0.5``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from pipeline.errors import FileFormatError, LumistageError
from pipeline.physics.rig import Camera, SampleRegion

DEFAULT_REGION = SampleRegion(center=(0.0, 0.0), size=(120.0, 120.0))
MAX_ABS = 1e12  # largest magnitude of a number in K, R, t or dist (pixels, mm): beyond it, a damaged file
MAX_SIDE = 65_536  # largest image width or height, pixels
MIN_FOCAL = 1e-3  # smallest focal length, pixels (a denormal one makes K^-1 infinite)


@dataclass(frozen=True)
class PinholeCamera:
    """Intrinsics K, distortion (OpenCV k1 k2 p1 p2 [k3]) and pose (world to camera)."""

    width: int
    height: int
    K: np.ndarray  # (3, 3)
    R: np.ndarray  # (3, 3) world -> camera rotation
    t: np.ndarray  # (3,) mm
    dist: np.ndarray = field(default_factory=lambda: np.zeros(5))

    @classmethod
    def from_rig(cls, camera: Camera) -> PinholeCamera:
        R = camera.rotation()
        intr = camera.intrinsics
        return cls(intr.width, intr.height, intr.matrix(), R, -R @ camera.position, np.zeros(5))

    @property
    def center(self) -> np.ndarray:
        """Centre of projection in world coordinates, mm."""
        return -self.R.T @ self.t

    @property
    def has_distortion(self) -> bool:
        return bool(np.any(self.dist != 0))

    def resized(self, width: int, height: int) -> PinholeCamera:
        """The same camera delivering images of ``width`` x ``height`` (binning, decimation)."""
        if (width, height) == (self.width, self.height):
            return self
        sx, sy = width / self.width, height / self.height
        K = self.K.copy()
        K[0, 0] *= sx
        K[1, 1] *= sy
        K[0, 1] *= sx
        K[0, 2] = (K[0, 2] + 0.5) * sx - 0.5
        K[1, 2] = (K[1, 2] + 0.5) * sy - 0.5
        return PinholeCamera(width, height, K, self.R, self.t, self.dist)

    def project(self, points: np.ndarray) -> np.ndarray:
        """World points (..., 3) to pixel coordinates (..., 2)."""
        import cv2

        pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        rvec, _ = cv2.Rodrigues(self.R)
        uv, _ = cv2.projectPoints(pts, rvec, self.t.astype(np.float64), self.K, self.dist)
        return uv.reshape(*np.shape(points)[:-1], 2)

    def pixel_rays(self) -> np.ndarray:
        """Unit world directions (H, W, 3) of the rays through every pixel centre."""
        u, v = np.meshgrid(np.arange(self.width, dtype=np.float64), np.arange(self.height, dtype=np.float64))
        if self.has_distortion:
            import cv2

            pts = np.stack([u, v], axis=-1).reshape(-1, 1, 2)
            norm = cv2.undistortPoints(pts, self.K, self.dist).reshape(self.height, self.width, 2)
            x, y = norm[..., 0], norm[..., 1]
        else:
            Kinv = np.linalg.inv(self.K)
            x = Kinv[0, 0] * u + Kinv[0, 1] * v + Kinv[0, 2]
            y = Kinv[1, 1] * v + Kinv[1, 2]
        d_cam = np.stack([x, y, np.ones_like(x)], axis=-1)
        d = d_cam @ self.R  # R^T d_cam for row vectors
        return d / np.linalg.norm(d, axis=-1, keepdims=True)

    def intersect_plane(self, plane_point: np.ndarray, plane_normal: np.ndarray
                        ) -> tuple[np.ndarray, np.ndarray]:
        """Per-pixel hit points (H, W, 3) on a plane, and where the plane is in front (H, W)."""
        rays = self.pixel_rays()
        c = self.center
        denom = rays @ plane_normal
        with np.errstate(divide="ignore", invalid="ignore"):
            s = ((plane_point - c) @ plane_normal) / denom
        hit = np.isfinite(s) & (s > 0)
        s = np.where(hit, s, 0.0)
        return c + s[..., None] * rays, hit

    def to_json(self) -> dict[str, Any]:
        return {"width": self.width, "height": self.height, "K": self.K.tolist(), "R": self.R.tolist(),
                "t": self.t.tolist(), "dist": self.dist.tolist()}

    @classmethod
    def from_json(cls, raw: Any, path: str, where: str) -> PinholeCamera:
        """Validate a camera block of a session manifest or calibration file.

        Every number must be a JSON number (not a string, not a boolean), finite and at most
        ``MAX_ABS`` in magnitude, so later arithmetic (R R^T, K^-1, projections) cannot overflow.
        """
        if not isinstance(raw, dict):
            raise FileFormatError(path, where, "must be an object")

        def arr(key: str, shape: tuple[int, ...] | None) -> np.ndarray:
            if key not in raw:
                raise FileFormatError(path, f"{where}.{key}", "is missing")
            if not _all_numbers(raw[key]):
                raise FileFormatError(path, f"{where}.{key}", "must be numbers")
            try:
                a = np.asarray(raw[key], dtype=np.float64)
            except (TypeError, ValueError, OverflowError):  # ragged lists; an integer beyond float64
                raise FileFormatError(path, f"{where}.{key}", f"must be numbers of magnitude <= {MAX_ABS:g}"
                                      ) from None
            if (shape is not None and a.shape != shape) or not np.all(np.isfinite(a)):
                raise FileFormatError(path, f"{where}.{key}", f"must be finite numbers of shape {shape}")
            if np.any(np.abs(a) > MAX_ABS):
                raise FileFormatError(path, f"{where}.{key}", f"must be numbers of magnitude <= {MAX_ABS:g}")
            return a

        for key in ("width", "height"):
            value = raw.get(key)
            if isinstance(value, bool) or not isinstance(value, int) or not 0 < value <= MAX_SIDE:
                raise FileFormatError(path, f"{where}.{key}", f"must be a positive integer <= {MAX_SIDE}")
        dist = arr("dist", None).reshape(-1)
        if dist.size not in (4, 5, 8, 12, 14):
            raise FileFormatError(path, f"{where}.dist", "must hold 4, 5, 8, 12 or 14 coefficients")
        R = arr("R", (3, 3))
        if not np.allclose(R @ R.T, np.eye(3), atol=1e-6):
            raise FileFormatError(path, f"{where}.R", "must be a rotation matrix")
        K = arr("K", (3, 3))
        if not (K[0, 0] >= MIN_FOCAL and K[1, 1] >= MIN_FOCAL):
            raise FileFormatError(path, f"{where}.K",
                                  f"focal lengths must be positive (at least {MIN_FOCAL:g} pixels)")
        if not np.allclose([K[1, 0], K[2, 0], K[2, 1], K[2, 2]], [0, 0, 0, 1], rtol=0, atol=1e-9):
            raise FileFormatError(path, f"{where}.K", "must be upper triangular with last row 0 0 1")
        return cls(raw["width"], raw["height"], K, R, arr("t", (3,)), dist)


def _all_numbers(value: Any, depth: int = 0) -> bool:
    """Whether ``value`` is a JSON number or (nested, at most 3 deep) lists of them; booleans are not."""
    if isinstance(value, list):
        return depth < 3 and all(_all_numbers(v, depth + 1) for v in value)
    return isinstance(value, int | float) and not isinstance(value, bool)


def as_pinhole(camera: Camera | PinholeCamera) -> PinholeCamera:
    if isinstance(camera, PinholeCamera):
        return camera
    if isinstance(camera, Camera):
        return PinholeCamera.from_rig(camera)
    raise LumistageError(f"not a camera model: {type(camera).__name__}")


def pixel_positions(camera: Camera | PinholeCamera, width: int, height: int,
                    region: SampleRegion | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(positions (H, W, 3) mm on z = 0, valid (H, W) inside the sample region) per pixel centre."""
    cam = as_pinhole(camera).resized(width, height)
    region = region or DEFAULT_REGION
    hits, front = cam.intersect_plane(np.zeros(3), np.array([0.0, 0.0, 1.0]))
    hits[..., 2] = 0.0
    valid = front & region.contains(hits[..., :2])
    return hits.astype(np.float64), valid
