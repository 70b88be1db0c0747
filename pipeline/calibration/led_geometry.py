"""LED geometry calibration: positions from a flat mirror, orientation, power and Ψ from the diffuse patch.

Positions (docs/calibration.md argues the choice of target): each LED is photographed alone
in a flat mirror at several known poses. The centroid of its image is a camera ray; reflected
in the mirror plane it is a line through the LED. Two or more poses give two or more lines,
and the LED is the point nearest to all of them (linear least squares).

Orientation, power and angular profile: each LED is photographed alone on the Lambertian patch
of known albedo ρ on the sample plane. With the LED's position known, a pixel seeing plane
point p records (Eq. 1 with a Lambertian BRDF)

    v(p) = ρ/π · E_l · Ψ_l(cos θ_l) · cos θ_l · cos θ_i / r²,   Ψ_l(c) = c^k_l,

so the tilt of n_l (2 angles), E_l and k_l are fitted by nonlinear least squares over the
patch's pixels, each weighted by its shot noise. Ψ is the documented cosine-power family
(docs/rigs.md); the patch sees each LED over a range of angles, and Ψ is only known there.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pipeline.acquisition.geometry import PinholeCamera
from pipeline.acquisition.mirror_target import MirrorPose
from pipeline.errors import LumistageError
from pipeline.physics.rig import Rig

HIGHLIGHT_WINDOW = 6  # px around the brightest pixel used for the centroid
HIGHLIGHT_MIN_PEAK = 40.0  # counts above the dark level; dimmer means "not seen"


class CalibrationDataError(LumistageError):
    """A calibration photograph or its data cannot give the asked-for result."""


@dataclass(frozen=True)
class Highlight:
    uv: np.ndarray  # (2,) sub-pixel centroid
    peak: float  # counts above the dark level
    total: np.ndarray  # (3,) counts summed over the spot, dark level removed (photometry)


def find_highlight(image: np.ndarray, saturation: float) -> Highlight | None:
    """Sub-pixel centroid (u, v) of the one bright spot of an OLAT mirror photograph, and its counts.

    None when there is no spot above the noise. Raises when the spot is saturated (the
    centroid would be biased): the caller shortens the exposure and retakes it.
    """
    grey = np.asarray(image, np.float64)
    grey = grey.mean(axis=-1) if grey.ndim == 3 else grey
    dark = float(np.median(grey))
    k = int(np.argmax(grey))
    y, x = divmod(k, grey.shape[1])
    peak = float(grey[y, x]) - dark
    if peak < HIGHLIGHT_MIN_PEAK:
        return None
    if grey[y, x] >= saturation:
        raise CalibrationDataError("the LED's mirror image is saturated")
    y0, y1 = max(0, y - HIGHLIGHT_WINDOW), min(grey.shape[0], y + HIGHLIGHT_WINDOW + 1)
    x0, x1 = max(0, x - HIGHLIGHT_WINDOW), min(grey.shape[1], x + HIGHLIGHT_WINDOW + 1)
    w = grey[y0:y1, x0:x1] - dark
    w = np.where(w > 0.02 * peak, w, 0.0)  # drops read noise around the spot
    ys, xs = np.mgrid[y0:y1, x0:x1]
    total = w.sum()
    uv = np.array([(xs * w).sum() / total, (ys * w).sum() / total])
    # photometry: the whole window, less the dark level its border shows (read noise is clipped at 0,
    # so the border's mean, not the median, is the level to remove)
    rgb = np.asarray(image, np.float64).reshape(grey.shape[0], grey.shape[1], -1)[y0:y1, x0:x1]
    border = np.concatenate([rgb[0], rgb[-1], rgb[1:-1, 0], rgb[1:-1, -1]])
    flux = rgb.sum(axis=(0, 1)) - border.mean(axis=0) * (rgb.shape[0] * rgb.shape[1])
    return Highlight(uv, peak, flux)


def pixel_ray(camera: PinholeCamera, uv: np.ndarray) -> np.ndarray:
    """Unit world direction of the ray through pixel coordinates ``uv`` (2,)."""
    if camera.has_distortion:
        import cv2

        xy = cv2.undistortPoints(np.asarray(uv, np.float64).reshape(1, 1, 2), camera.K, camera.dist)[0, 0]
        d_cam = np.array([xy[0], xy[1], 1.0])
    else:
        d_cam = np.linalg.solve(camera.K, np.array([uv[0], uv[1], 1.0]))
    d = camera.R.T @ d_cam
    return d / np.linalg.norm(d)


def reflected_line(camera: PinholeCamera, pose: MirrorPose, uv: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(point, unit direction) of the line through the LED seen at ``uv`` in the mirror."""
    d = pixel_ray(camera, uv)
    c = camera.center
    s = ((pose.center - c) @ pose.normal) / (d @ pose.normal)
    return c + s * d, pose.reflect_direction(d)


def triangulate(lines: list[tuple[np.ndarray, np.ndarray]]) -> tuple[np.ndarray, float]:
    """The point nearest (least squares) to two or more lines, and its RMS distance to them (mm)."""
    if len(lines) < 2:
        raise CalibrationDataError(f"an LED seen in {len(lines)} mirror pose(s) cannot be triangulated")
    a, b = np.zeros((3, 3)), np.zeros(3)
    for p, d in lines:
        proj = np.eye(3) - np.outer(d, d)
        a += proj
        b += proj @ p
    if np.linalg.cond(a) > 1e8:
        raise CalibrationDataError("the mirror lines of an LED are parallel; use poses further apart")
    x = np.linalg.solve(a, b)
    dist = [np.linalg.norm((np.eye(3) - np.outer(d, d)) @ (x - p)) for p, d in lines]
    return x, float(np.sqrt(np.mean(np.square(dist))))


@dataclass
class OrientationFit:
    normal: np.ndarray  # (3,) unit
    power_rgb: np.ndarray  # (3,) E_l per channel
    exponent: float  # k_l of Ψ_l(c) = c^k_l
    cos_range: tuple[float, float]  # the cosines θ_l the patch saw
    residual: float  # weighted RMS relative residual


def _tilted(n0: np.ndarray, a: float, b: float) -> np.ndarray:
    helper = np.array([0.0, 0.0, 1.0]) if abs(n0[2]) < 0.9 else np.array([1.0, 0.0, 0.0])
    u = np.cross(helper, n0)
    u /= np.linalg.norm(u)
    v = np.cross(n0, u)
    n = n0 + a * u + b * v
    return n / np.linalg.norm(n)


def _lambert(position: np.ndarray, normal: np.ndarray, points: np.ndarray
             ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(cos θ_l, cos θ_i / r², in-front mask) of plane points (n, 3) lit by an LED."""
    d = position[None] - points
    r2 = np.einsum("ij,ij->i", d, d)
    w = d / np.sqrt(r2)[:, None]
    cos_l = -(w @ normal)
    return cos_l, np.clip(w[:, 2], 0, None) / r2, cos_l > 0


@dataclass(frozen=True)
class MirrorFlux:
    """What one mirror photograph says about an LED's emission towards the mirror.

    The flux the camera collects from the LED's mirror image is R · E_l Ψ_l(cos θ) cos θ / d²
    (the emitter's intensity over the unfolded distance d from the LED via the mirror to the
    camera), with θ between n_l and ``direction``, the direction from the LED to the mirror.
    """

    direction: np.ndarray  # (3,) unit, from the LED to where its light meets the mirror
    distance: float  # mm, LED -> mirror -> camera centre
    flux: float  # grey, in lumitexel units x steradians, divided by the mirror's reflectance


FLUX_REL_SIGMA = 0.01  # weight of a mirror photometry residual: 1 % (shot noise, edge pixels)


def fit_orientation(position: np.ndarray, nominal_normal: np.ndarray, points: np.ndarray,
                    radiance: np.ndarray, albedo: float, electrons_per_unit: float,
                    mirror: list[MirrorFlux] | None = None) -> OrientationFit:
    """Normal, E_l (RGB) and Ψ_l exponent from one OLAT photograph of the Lambertian patch.

    ``points`` (n, 3) are the plane points the pixels see, ``radiance`` (n, 3) their values in
    lumitexel units, ``electrons_per_unit`` what one unit gives in electrons (for the weights).
    ``mirror`` adds the LED's mirror photographs: they see it from other angles than the
    patch does, which separates the tilt of n_l from Ψ's exponent.
    """
    from scipy.optimize import least_squares

    grey = radiance.mean(axis=1)
    if not np.any(grey > 0):
        raise CalibrationDataError("the LED lights none of the patch's pixels")
    sigma = np.sqrt(np.maximum(grey, 0.02 * grey.max()) / electrons_per_unit)

    def model(x: np.ndarray) -> np.ndarray:
        n = _tilted(nominal_normal, x[0], x[1])
        cos_l, geo, front = _lambert(position, n, points)
        c = np.clip(cos_l, 1e-9, 1.0)
        return np.where(front, albedo / np.pi * np.exp(x[2]) * c ** (1.0 + x[3]) * geo, 0.0)

    mirror = mirror or []
    m_dir = np.array([m.direction for m in mirror]).reshape(-1, 3)
    m_d2 = np.array([m.distance**2 for m in mirror])
    m_flux = np.array([m.flux for m in mirror])

    def mirror_model(x: np.ndarray) -> np.ndarray:
        c = np.clip(m_dir @ _tilted(nominal_normal, x[0], x[1]), 1e-9, 1.0)
        return np.exp(x[2]) * c ** (1.0 + x[3]) / m_d2

    def resid(x: np.ndarray) -> np.ndarray:
        r = (model(x) - grey) / sigma
        if not len(mirror):
            return r
        return np.concatenate([r, (mirror_model(x) - m_flux) / (FLUX_REL_SIGMA * m_flux)])

    cos0, geo0, front0 = _lambert(position, nominal_normal, points)
    shape0 = np.where(front0, albedo / np.pi * np.clip(cos0, 0, 1) * geo0, 0.0)
    e0 = float(grey.sum() / max(shape0.sum(), 1e-30))
    sol = least_squares(resid, np.array([0.0, 0.0, np.log(e0), 0.0]), method="trf",
                        bounds=([-0.5, -0.5, np.log(e0) - 5, 0.0], [0.5, 0.5, np.log(e0) + 5, 20.0]),
                        x_scale=np.array([0.01, 0.01, 0.1, 0.1]), xtol=1e-12, ftol=1e-12)
    n = _tilted(nominal_normal, sol.x[0], sol.x[1])
    e = float(np.exp(sol.x[2]))
    shape = model(sol.x) / e
    chroma = radiance.T @ shape / max(float(shape @ shape), 1e-30)  # per-channel E by least squares
    cos_l, _, front = _lambert(position, n, points)
    lit = front & (grey > 0.02 * grey.max())
    rel = float(np.sqrt(np.mean(np.square((model(sol.x) - grey)[lit] / grey.max()))))
    return OrientationFit(n, chroma, float(sol.x[3]), (float(cos_l[lit].min()), float(cos_l[lit].max())), rel)


def perturb_rig_values(positions: np.ndarray, normals: np.ndarray, seed: int, position_mm: tuple[float, float]
                       = (1.0, 2.0), normal_deg: tuple[float, float] = (1.5, 2.5),
                       exponent: tuple[float, float] = (0.3, 2.0)
                       ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """A *true* rig for tests and demos: each LED moved 1-2 mm and tilted 1.5-2.5° in a random
    direction, with its own cosine-power Ψ exponent and ±5 % RGB power. Returns
    (positions, normals, exponents, power factors (c, 3))."""
    rng = np.random.default_rng(seed)
    c = positions.shape[0]
    step = rng.normal(size=(c, 3))
    step *= (rng.uniform(*position_mm, c) / np.linalg.norm(step, axis=1))[:, None]
    tilt = np.radians(rng.uniform(*normal_deg, c))
    axis = np.cross(normals, rng.normal(size=(c, 3)))
    axis /= np.linalg.norm(axis, axis=1, keepdims=True)
    new_n = normals * np.cos(tilt)[:, None] + axis * np.sin(tilt)[:, None]
    new_n /= np.linalg.norm(new_n, axis=1, keepdims=True)
    return positions + step, new_n, rng.uniform(*exponent, c), rng.uniform(0.95, 1.05, (c, 3))


def profile_error(k_true: float, k_est: float, cos_range: tuple[float, float]) -> float:
    """Largest relative error of Ψ_est = c^k_est against Ψ_true = c^k_true over the seen cosines."""
    c = np.linspace(cos_range[0], cos_range[1], 64)
    return float(np.max(np.abs(c ** (k_est - k_true) - 1.0)))


def perturbed_rig(nominal: Rig, seed: int) -> Rig:
    """``nominal`` with every LED perturbed as ``perturb_rig_values`` does, as a version-2 rig."""
    from pipeline.physics.rig import led_list_document, rig_from_dict

    pos, nrm, exps, factor = perturb_rig_values(nominal.positions, nominal.normals, seed)
    profiles = [{"type": "cosine_power", "exponent": float(k)} for k in exps]
    doc = led_list_document(nominal, pos, nrm, nominal.power_rgb * factor, profiles,
                            f"{nominal.name} perturbed (seed {seed}): the true rig of a virtual calibration")
    return rig_from_dict(doc, f"<{nominal.name} perturbed, seed {seed}>")


def true_rig_from_spec(spec: str, nominal: Rig) -> Rig:
    """The rig a virtual run's devices really have, from ``perturbed:SEED`` or a rig name/file.

    Shared by ``calibrate led-geometry`` and ``demo``: the virtual controller and camera light
    and render with this rig while the calibration or the reconstruction believes ``nominal``
    (or a rig file), so it must drive the same LEDs.
    """
    from pipeline.physics.rig import load_rig

    text = spec.strip()
    if text.startswith("perturbed"):
        head, _, seed = text.partition(":")
        try:
            if head != "perturbed":
                raise ValueError(head)
            rig = perturbed_rig(nominal, int(seed or "0"))
        except ValueError:
            raise LumistageError(f"--true-rig {spec!r}: expected perturbed:SEED (SEED an integer >= 0) "
                                 "or a rig file") from None
    else:
        rig = load_rig(text)
    if rig.num_leds != nominal.num_leds:
        raise LumistageError(f"--true-rig {spec!r}: rig {rig.name!r} has {rig.num_leds} LEDs, rig "
                             f"{nominal.name!r} {nominal.num_leds}; a true rig must drive the same LEDs")
    return rig
