"""LED geometry calibration on the virtual rig, and its figures against the true rig.

The virtual controller and cameras serve a *true* rig (by default the nominal one perturbed,
``led_geometry.perturbed_rig``); the calibration sees only the nominal rig and the photographs.
"""

from __future__ import annotations

from collections.abc import Callable, Generator
from typing import Any

import numpy as np

from pipeline.calibration.led_capture import LedCalibration, LedProgress, calibrate_leds
from pipeline.calibration.led_geometry import profile_error
from pipeline.errors import LumistageError
from pipeline.physics.rig import Rig


def select_leds(rig: Rig, every: int = 1, board: str | None = None) -> np.ndarray:
    """LED indices to calibrate: every ``every``-th LED, of one board or of all."""
    if every < 1:
        raise LumistageError(f"--every must be >= 1, got {every}")
    idx = np.arange(rig.num_leds)
    if board is not None:
        names = [b.name for b in rig.boards]
        if board not in names:
            raise LumistageError(f"--board {board!r}: rig {rig.name!r} has boards {', '.join(names)}")
        idx = idx[rig.board_index == names.index(board)]
    return idx[::every]


def run_virtual(nominal: Rig, true_rig: Rig, leds: np.ndarray, *, scale: int = 2, binning: int = 1,
                seed: int = 0, albedo: float = 0.8, patch_frames: int = 4, mirror_photometry: bool = True,
                client: Any = None, led_state: Callable[[], np.ndarray] | None = None
                ) -> Generator[LedProgress, None, LedCalibration]:
    """The whole calibration with the virtual rig photographing the mirror and the patch.

    ``client`` and ``led_state``: a virtual controller already open (the studio's connection)
    and what its LEDs show; without them a virtual controller is started for this run. Either
    way the cameras photograph ``true_rig``: the controller only switches LEDs.
    """
    from pipeline.acquisition.mirror_target import VirtualMirrorCamera, mirror_poses
    from pipeline.acquisition.samples import DIFFUSE_PATCH_ALBEDO, builtin_sample
    from pipeline.acquisition.virtual_camera import VirtualCamera
    from pipeline.device import LedControllerClient, start_virtual_controller

    if true_rig.num_leds != nominal.num_leds:
        raise LumistageError(f"the true rig has {true_rig.num_leds} LEDs, the nominal {nominal.num_leds}")
    if abs(albedo - DIFFUSE_PATCH_ALBEDO) > 1e-12:
        raise LumistageError(f"the virtual diffuse patch has albedo {DIFFUSE_PATCH_ALBEDO}, not {albedo}")
    if (client is None) != (led_state is None):
        raise LumistageError("run_virtual: give both the controller client and its LED state, or neither")

    def run(controller: Any, state: Callable[[], np.ndarray]) -> Generator[LedProgress, None, LedCalibration]:
        patch = VirtualCamera(true_rig, builtin_sample("diffuse-patch", 256), state, binning=binning,
                              seed=seed + 1)
        poses = mirror_poses(nominal)

        def mirror_camera(pose: Any) -> VirtualMirrorCamera:
            return VirtualMirrorCamera(true_rig, pose, state, scale=scale, seed=seed)

        try:
            return (yield from calibrate_leds(nominal, controller, mirror_camera, patch, poses, leds, albedo,
                                              patch_frames, mirror_photometry))
        finally:
            patch.close()

    if client is not None and led_state is not None:
        return (yield from run(client, led_state))
    handle = start_virtual_controller(true_rig)
    try:
        own = LedControllerClient.open(handle.url)
        try:
            return (yield from run(own, handle.controller.led_state))
        finally:
            own.close()
    finally:
        handle.stop()


def _stats(values: np.ndarray) -> dict[str, float]:
    if not values.size:
        return {"median": float("nan"), "p95": float("nan"), "max": float("nan")}
    return {"median": float(np.median(values)), "p95": float(np.percentile(values, 95)),
            "max": float(values.max())}


def _angle_deg(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.degrees(np.arccos(np.clip(np.sum(a * b, axis=1), -1.0, 1.0)))


def figures(nominal: Rig, true_rig: Rig, cal: LedCalibration) -> dict[str, Any]:
    """Errors of the calibrated and of the nominal values against the true rig, per calibrated LED."""
    ok = np.array([k for k in cal.leds if int(k) in cal.fits], int)
    true_k = np.array([p.exponent if p.kind == "cosine_power" else 0.0
                       for b in true_rig.boards for p in b.profiles()])
    psi = np.array([profile_error(true_k[k], cal.exponents[k], cal.fits[int(k)].cos_range) for k in ok])
    psi_nominal = np.array([profile_error(true_k[k], 0.0, cal.fits[int(k)].cos_range) for k in ok])
    out = {
        "leds_asked": len(cal.leds), "leds_calibrated": len(ok), "unresolved": cal.unresolved,
        "position_error_mm": _stats(np.linalg.norm(cal.positions[ok] - true_rig.positions[ok], axis=1)),
        "normal_error_deg": _stats(_angle_deg(cal.normals[ok], true_rig.normals[ok])),
        "profile_error_rel": _stats(psi),
        "power_error_rel": _stats(np.abs(cal.power_rgb[ok] / true_rig.power_rgb[ok] - 1).max(axis=1)),
        "nominal": {
            "position_error_mm": _stats(np.linalg.norm(nominal.positions[ok] - true_rig.positions[ok],
                                                       axis=1)),
            "normal_error_deg": _stats(_angle_deg(nominal.normals[ok], true_rig.normals[ok])),
            "profile_error_rel": _stats(psi_nominal),
        },
        "triangulation_rms_mm": _stats(np.array([cal.line_rms_mm[int(k)] for k in ok])),
        "patch_fit_residual_rel": _stats(np.array([cal.fits[int(k)].residual for k in ok])),
    }
    return out
