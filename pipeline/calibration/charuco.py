"""Camera calibration from ChArUco views, and the virtual rig's renderer of those views.

Intrinsics and distortion come from several views of the board in different poses
(``cv2.calibrateCamera`` over the ChArUco corners, ``CharucoDetector`` then
``board.matchImagePoints``). The pose comes from one *plane view*: the board lying flat
on the sample plane, centred on the origin, its columns along world +x and its rows
towards the front (world -y). Its board-to-camera pose composed with that known
placement gives the world-to-camera pose, hence the pixel-to-sample-plane mapping.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pipeline.acquisition.geometry import PinholeCamera
from pipeline.errors import LumistageError


@dataclass(frozen=True)
class BoardSpec:
    """A ChArUco board: squares (columns x rows), square and marker side in mm, ArUco dictionary."""

    columns: int = 9
    rows: int = 7
    square_mm: float = 12.0
    marker_mm: float = 9.0
    dictionary: str = "DICT_4X4_50"

    @property
    def size_mm(self) -> tuple[float, float]:
        return self.columns * self.square_mm, self.rows * self.square_mm

    def board(self):  # type: ignore[no-untyped-def]
        import cv2

        if not hasattr(cv2.aruco, self.dictionary):
            raise LumistageError(f"unknown ArUco dictionary {self.dictionary!r}")
        d = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, self.dictionary))
        return cv2.aruco.CharucoBoard((self.columns, self.rows), self.square_mm, self.marker_mm, d)

    def plane_pose(self) -> tuple[np.ndarray, np.ndarray]:
        """Board-to-world (R, t) of the board lying on the sample plane as documented."""
        w, h = self.size_mm
        return np.diag([1.0, -1.0, -1.0]), np.array([-w / 2, h / 2, 0.0])


def tilted_pose(spec: BoardSpec, tilt_x_deg: float, tilt_y_deg: float, lift_mm: float = 0.0,
                shift_mm: tuple[float, float] = (0.0, 0.0)) -> tuple[np.ndarray, np.ndarray]:
    """The plane pose rotated about the board centre by tilts about world x and y, then lifted."""
    import cv2

    R0, _ = spec.plane_pose()
    w, h = spec.size_mm
    centre_b = np.array([w / 2, h / 2, 0.0])
    Rx, _ = cv2.Rodrigues(np.array([np.radians(tilt_x_deg), 0.0, 0.0]))
    Ry, _ = cv2.Rodrigues(np.array([0.0, np.radians(tilt_y_deg), 0.0]))
    R = Ry @ Rx @ R0
    centre_w = np.array([shift_mm[0], shift_mm[1], lift_mm])
    return R, centre_w - R @ centre_b


def render_view(camera: PinholeCamera, spec: BoardSpec, pose: tuple[np.ndarray, np.ndarray], *,
                supersample: int = 3, px_per_mm: float = 8.0, noise: float = 1.5, seed: int = 0,
                background: float = 0.35) -> np.ndarray:
    """uint8 grey photograph of the board at ``pose`` (board to world) through ``camera``."""
    import cv2

    board = spec.board()
    w_mm, h_mm = spec.size_mm
    tex = board.generateImage((round(w_mm * px_per_mm), round(h_mm * px_per_mm)), marginSize=0, borderBits=1)
    tex = tex.astype(np.float32) / 255.0 * 0.85 + 0.05  # paper white 0.9, ink 0.05
    R_b, t_b = pose
    normal = R_b[:, 2]
    s = supersample
    acc = np.zeros((camera.height, camera.width), np.float64)
    Kinv = np.linalg.inv(camera.K)
    c = camera.center
    for i in range(s):
        for j in range(s):
            u, v = np.meshgrid(np.arange(camera.width) + (j + 0.5) / s - 0.5,
                               np.arange(camera.height) + (i + 0.5) / s - 0.5)
            if camera.has_distortion:
                pts = np.stack([u, v], -1).reshape(-1, 1, 2)
                xy = cv2.undistortPoints(pts, camera.K, camera.dist).reshape(camera.height, camera.width, 2)
                d_cam = np.concatenate([xy, np.ones((*xy.shape[:2], 1))], -1)
            else:
                d_cam = np.stack([u, v, np.ones_like(u)], -1) @ Kinv.T
            d = d_cam @ camera.R
            denom = d @ normal
            with np.errstate(divide="ignore", invalid="ignore"):
                lam = ((t_b - c) @ normal) / denom
            hit = c + lam[..., None] * d
            xb = (hit - t_b) @ R_b  # board coordinates (x, y, ~0), mm
            col = np.floor(xb[..., 0] * px_per_mm).astype(np.int64)
            row = np.floor(xb[..., 1] * px_per_mm).astype(np.int64)
            on = (lam > 0) & (col >= 0) & (row >= 0) & (col < tex.shape[1]) & (row < tex.shape[0])
            val = np.full(col.shape, background)
            val[on] = tex[row[on], col[on]]
            acc += val
    img = acc / (s * s) * 230.0
    img += np.random.default_rng(seed).normal(0.0, noise, img.shape)
    return np.clip(np.round(img), 0, 255).astype(np.uint8)


@dataclass
class CameraCalibration:
    camera: PinholeCamera
    rms_px: float
    views_used: int
    corners: int


def detect(spec: BoardSpec, image: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(object points (N, 3), image points (N, 2)) of the ChArUco corners found in an image."""
    import cv2

    gray = image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_RGB2GRAY)
    if gray.dtype != np.uint8:
        gray = np.clip(gray / max(float(gray.max()), 1e-9) * 255, 0, 255).astype(np.uint8)
    board = spec.board()
    corners, ids, _, _ = cv2.aruco.CharucoDetector(board).detectBoard(gray)
    if ids is None or len(ids) < 6:
        return np.zeros((0, 3)), np.zeros((0, 2))
    obj, img = board.matchImagePoints(corners, ids)
    return obj.reshape(-1, 3).astype(np.float64), img.reshape(-1, 2).astype(np.float64)


def _usable(obj: np.ndarray, img: np.ndarray) -> bool:
    """Enough corners, not all on one board line, and a well-defined homography."""
    import cv2

    if len(obj) < 8 or len(np.unique(obj[:, 0])) < 3 or len(np.unique(obj[:, 1])) < 2:
        return False
    H, _ = cv2.findHomography(obj[:, :2], img, 0)
    return H is not None and H.shape == (3, 3)


def calibrate_camera(spec: BoardSpec, views: list[np.ndarray], plane_view: np.ndarray,
                     fix_k3: bool = True) -> CameraCalibration:
    """Intrinsics from ``views`` (+ the plane view), pose from ``plane_view`` lying on the sample plane."""
    import cv2

    obj_pts, img_pts = [], []
    for img in [plane_view, *views]:
        o, i = detect(spec, img)
        if _usable(o, i):
            obj_pts.append(o.astype(np.float32).reshape(-1, 1, 3))  # OpenCV 5 wants (N, 1, 3)
            img_pts.append(i.astype(np.float32).reshape(-1, 1, 2))
    if len(obj_pts) < 3:
        raise LumistageError(f"ChArUco board found in only {len(obj_pts)} images; calibration needs at "
                             "least 3 views (more, at varied tilts, give a better focal length)")
    h, w = plane_view.shape[:2]
    flags = cv2.CALIB_FIX_K3 if fix_k3 else 0
    rms, K, dist, _, _ = cv2.calibrateCamera(obj_pts, img_pts, (w, h), None, None, flags=flags)
    o, i = detect(spec, plane_view)
    if len(o) < 6:
        raise LumistageError("the plane view (board lying on the sample plane) shows too few ChArUco corners")
    ok, rvec, tvec = cv2.solvePnP(o, i, K, dist, flags=cv2.SOLVEPNP_ITERATIVE)
    if not ok:
        raise LumistageError("could not solve the board pose in the plane view")
    R_bc, _ = cv2.Rodrigues(rvec)
    R_pl, t_pl = spec.plane_pose()
    R = R_bc @ R_pl.T
    t = tvec.reshape(3) - R @ t_pl
    cam = PinholeCamera(w, h, K, R, t, dist.reshape(-1))
    return CameraCalibration(cam, float(rms), len(obj_pts), sum(len(p) for p in obj_pts))


def standard_views(spec: BoardSpec) -> list[tuple[np.ndarray, np.ndarray]]:
    """The board poses the virtual rig photographs: tilts up to 35 degrees, shifted towards the corners."""
    tilts = [(30, 0), (-30, 0), (0, 30), (0, -30), (22, 22), (-22, 22), (22, -22), (-22, -22),
             (35, 12), (-12, -35), (12, 35), (-35, -12)]
    return [tilted_pose(spec, tx, ty, lift_mm=8 + 4 * (k % 3),
                        shift_mm=(6 * (k % 3 - 1), 5 * (k % 2 * 2 - 1))) for k, (tx, ty) in enumerate(tilts)]
