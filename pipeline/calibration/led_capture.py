"""Running LED geometry calibration on a rig: the OLAT captures and the per-LED fits.

A generator (docs/calibration.md): it yields ``LedProgress`` after each photograph, so the
CLI prints and the studio shows progress per LED and can cancel between photographs, and it
returns the ``LedCalibration``. The LEDs are driven through the controller protocol
(``set_leds`` / ``all_off``); with the virtual rig, a virtual controller serves a *true* rig
that the cameras photograph, while the calibration only knows the nominal rig.
"""

from __future__ import annotations

from collections.abc import Callable, Generator
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from pipeline.acquisition.camera import FULL_SCALE
from pipeline.acquisition.geometry import PinholeCamera
from pipeline.acquisition.mirror_target import MIRROR_REFLECTANCE, MirrorPose, mirror_image_visible
from pipeline.calibration.led_geometry import (
    CalibrationDataError,
    MirrorFlux,
    OrientationFit,
    find_highlight,
    fit_orientation,
    pixel_ray,
    reflected_line,
    triangulate,
)
from pipeline.physics.rig import Rig, led_list_document

TARGET_LEVEL = 0.7  # exposures aim the brightest pixel at 70 % of full scale


@dataclass
class LedProgress:
    stage: str  # "mirror" | "patch"
    done: int
    total: int
    led: int
    detail: str = ""
    pose: int = -1  # mirror stage: the pose's index in ``poses`` (-1 on the patch)
    poses: int = 0  # mirror stage: how many poses there are


@dataclass
class LedCalibration:
    leds: np.ndarray  # calibrated LED indices
    positions: np.ndarray  # (c, 3): calibrated where resolved, nominal elsewhere
    normals: np.ndarray
    power_rgb: np.ndarray
    exponents: np.ndarray  # (c,) Ψ_l = c^k; nominal uniform LEDs 0
    line_rms_mm: dict[int, float] = field(default_factory=dict)  # triangulation residual per LED
    poses_seen: dict[int, int] = field(default_factory=dict)  # mirror poses that showed the LED
    fits: dict[int, OrientationFit] = field(default_factory=dict)
    unresolved: dict[int, str] = field(default_factory=dict)  # LED -> why it kept its nominal values

    def rig_document(self, nominal: Rig, description: str) -> dict[str, Any]:
        profiles = [{"type": "cosine_power", "exponent": float(k)} if k > 0 else {"type": "uniform"}
                    for k in self.exponents]
        return led_list_document(nominal, self.positions, self.normals, self.power_rgb, profiles, description)


def _capture(controller: Any, camera: Any, led: int, exposure: float) -> tuple[np.ndarray, float]:
    """One OLAT photograph, halving the exposure while it is saturated."""
    for _ in range(12):
        controller.set_leds([led], [255])
        img = camera.capture(exposure)
        controller.all_off()
        if float(np.max(img)) < FULL_SCALE:
            return img, exposure
        exposure /= 2
    raise CalibrationDataError(f"LED {led}: still saturated at {exposure:g} s")


def calibrate_leds(nominal: Rig, controller: Any, mirror_camera: Callable[[MirrorPose], Any],
                   patch_camera: Any, poses: list[MirrorPose], leds: np.ndarray, albedo: float,
                   patch_frames: int = 4, mirror_photometry: bool = True
                   ) -> Generator[LedProgress, None, LedCalibration]:
    """Calibrate ``leds`` of ``nominal``: mirror OLAT per pose, then patch OLAT per LED.

    ``patch_frames`` photographs of the patch are averaged per LED (shot noise is what limits
    the normal); ``mirror_photometry`` adds the mirror images' brightness to that fit.
    """
    if patch_frames < 1:
        raise CalibrationDataError(f"patch frames must be >= 1, got {patch_frames}")
    leds = np.asarray(leds, int)
    cal = LedCalibration(leds, nominal.positions.copy(), nominal.normals.copy(), nominal.power_rgb.copy(),
                         np.zeros(nominal.num_leds))
    lines: dict[int, list[tuple[np.ndarray, np.ndarray]]] = {int(k): [] for k in leds}
    fluxes: dict[int, list[float]] = {int(k): [] for k in leds}  # grey flux per line, see MirrorFlux
    area = np.array([b.led_size[0] * b.led_size[1] for b in nominal.boards for _ in range(b.num_leds)])
    # only the LEDs the nominal rig predicts inside each pose's mirror are photographed
    plan = []
    for i, pose in enumerate(poses):
        cam0 = mirror_camera(pose)
        seen = mirror_image_visible(pose, cam0.model, nominal.positions[leds], margin=4.0)
        plan.append((i, pose, leds[seen]))
    total = sum(len(p[2]) for p in plan)
    done = 0
    for i, pose, subset in plan:
        if not len(subset):
            continue
        cam = mirror_camera(pose)
        for led in subset:
            peak = MIRROR_REFLECTANCE * nominal.power_rgb[led].max() * 1.2 / area[led]
            exposure = float(np.clip(TARGET_LEVEL * FULL_SCALE / (peak * cam.counts_per_unit_s),
                                     cam.min_exposure_s, cam.max_exposure_s))
            img, exposure = _capture(controller, cam, int(led), exposure)
            spot = find_highlight(img, FULL_SCALE)
            if spot is not None:
                lines[int(led)].append(reflected_line(cam.model, pose, spot.uv))
                # counts -> radiance x pixel solid angle (1 / (fx fy) cos³ of the off-axis angle)
                ray = cam.model.R @ pixel_ray(cam.model, spot.uv)
                omega = ray[2] ** 3 / (cam.model.K[0, 0] * cam.model.K[1, 1])
                fluxes[int(led)].append(float(spot.total.mean()) * omega
                                        / (exposure * cam.counts_per_unit_s * MIRROR_REFLECTANCE))
            done += 1
            yield LedProgress("mirror", done, total, int(led), "seen" if spot is not None else "not seen",
                              i, len(poses))
    for led, ls in lines.items():
        cal.poses_seen[led] = len(ls)
        try:
            cal.positions[led], cal.line_rms_mm[led] = triangulate(ls)
        except CalibrationDataError as exc:
            cal.unresolved[led] = str(exc)
    # orientation, power and Ψ from the diffuse patch
    model: PinholeCamera = patch_camera.model
    hits, _ = model.intersect_plane(np.zeros(3), np.array([0.0, 0.0, 1.0]))
    pix = patch_camera.pixels  # the pixels that see the patch
    points = hits.reshape(-1, 3)[pix]
    per_unit_e = patch_camera.electrons_per_unit_s
    cam_center = model.center
    todo = [int(k) for k in leds if int(k) not in cal.unresolved]
    for j, led in enumerate(todo):
        pos = cal.positions[led]
        d = pos[None] - points
        r2 = np.einsum("ij,ij->i", d, d)
        w = d / np.sqrt(r2)[:, None]
        pred = (albedo / np.pi * nominal.power_rgb[led].max() * 1.2
                * np.clip(-(w @ nominal.normals[led]), 0, 1) * np.clip(w[:, 2], 0, None) / r2).max()
        level = max(pred * patch_camera.counts_per_unit_s, 1e-30)
        exposure = float(np.clip(TARGET_LEVEL * FULL_SCALE / level, patch_camera.min_exposure_s,
                                 patch_camera.max_exposure_s))
        img, exposure = _capture(controller, patch_camera, led, exposure)
        frames = [img] + [_capture(controller, patch_camera, led, exposure)[0]
                          for _ in range(patch_frames - 1)]
        img = np.mean(frames, axis=0)
        radiance = img.reshape(-1, 3)[pix] / (exposure * patch_camera.counts_per_unit_s)
        mirror = []
        for (hit, _d), flux in zip(lines[led], fluxes[led], strict=True):
            to_mirror = hit - pos
            dist = float(np.linalg.norm(to_mirror) + np.linalg.norm(cam_center - hit))
            mirror.append(MirrorFlux(to_mirror / np.linalg.norm(to_mirror), dist, flux))
        try:
            fit = fit_orientation(pos, nominal.normals[led], points, radiance, albedo,
                                  per_unit_e * exposure * len(frames), mirror if mirror_photometry else None)
        except CalibrationDataError as exc:
            cal.unresolved[led] = str(exc)
        else:
            cal.fits[led] = fit
            cal.normals[led], cal.power_rgb[led], cal.exponents[led] = fit.normal, fit.power_rgb, fit.exponent
        yield LedProgress("patch", j + 1, len(todo), led)
    return cal
