"""Per-texel confidence maps of a reconstruction: files in the maps folder (docs/maps.md).

    normal_std.exr     Y = standard deviation of the normal's direction, degrees
    tangent_std.exr    Y = standard deviation of the tangent's angle about the normal, degrees
    alpha_log_std.exr  R = standard deviation of ln αx, G = of ln αy, B = 0
    confidence.json    format "lumistage-confidence" version 1: method, noise level, caps, medians
    normal_std.png, alpha_log_std.png   previews (inferno, ranges stated in confidence.json)

They come from pipeline.fit.confidence (the fit's Jacobian at the measurements' noise level);
a texel no measurement constrains holds the cap. Maps folders written before these files
simply have none (``load_confidence`` returns None).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from pipeline.errors import FileFormatError

CONFIDENCE_FORMAT = "lumistage-confidence"
CONFIDENCE_VERSION = 1
FILES = ("normal_std.exr", "tangent_std.exr", "alpha_log_std.exr", "confidence.json", "normal_std.png",
         "alpha_log_std.png")
STEMS = ("normal_std", "tangent_std", "alpha_log_std")
PREVIEW_NORMAL_DEG = 10.0  # normal_std.png: 0 .. this many degrees
PREVIEW_LOG_ALPHA = 1.0  # alpha_log_std.png: 0 .. this (the larger of the two)
# a texel's roughness counts as undetermined where the larger std of ln α exceeds this: a factor
# of e^0.5 = 1.65 either way (docs/reconstruction.md, "Are the lobes in the measurements?")
UNDETERMINED_LOG_ALPHA = 0.5


@dataclass
class ConfidenceMaps:
    normal_std_deg: np.ndarray  # (H, W) float32
    tangent_std_deg: np.ndarray
    log_alpha_x_std: np.ndarray
    log_alpha_y_std: np.ndarray
    metadata: dict[str, Any] = field(default_factory=dict)

    @property
    def shape(self) -> tuple[int, int]:
        return self.normal_std_deg.shape  # type: ignore[return-value]


def save_confidence(conf: ConfidenceMaps, folder: str | Path) -> None:
    """Write the files above into ``folder`` (each atomic)."""
    from pipeline.exr import write_exr
    from pipeline.fileio import atomic_write_bytes, atomic_write_json
    from pipeline.maps.colormaps import png_bytes, sequential

    folder = Path(folder)
    write_exr(folder / "normal_std.exr", conf.normal_std_deg.astype(np.float32), {"units": "degrees"})
    write_exr(folder / "tangent_std.exr", conf.tangent_std_deg.astype(np.float32), {"units": "degrees"})
    alpha = np.stack([conf.log_alpha_x_std, conf.log_alpha_y_std, np.zeros_like(conf.log_alpha_x_std)], -1)
    write_exr(folder / "alpha_log_std.exr", alpha.astype(np.float32), {"units": "std of ln alpha"})
    atomic_write_bytes(folder / "normal_std.png",
                       png_bytes(sequential(conf.normal_std_deg, 0.0, PREVIEW_NORMAL_DEG)))
    atomic_write_bytes(folder / "alpha_log_std.png", png_bytes(sequential(
        np.maximum(conf.log_alpha_x_std, conf.log_alpha_y_std), 0.0, PREVIEW_LOG_ALPHA)))
    atomic_write_json(folder / "confidence.json", {
        "format": CONFIDENCE_FORMAT, "version": CONFIDENCE_VERSION, **conf.metadata,
        "previews": {"normal_std.png": [0.0, PREVIEW_NORMAL_DEG],
                     "alpha_log_std.png": [0.0, PREVIEW_LOG_ALPHA]}})


def load_confidence(folder: str | Path, shape: tuple[int, int] | None = None) -> ConfidenceMaps | None:
    """The confidence maps of a maps folder, or None when it has none; each file checked."""
    from pipeline.exr import read_exr
    from pipeline.fileio import read_json

    folder = Path(folder)
    if not (folder / "confidence.json").exists():
        return None
    meta = read_json(folder / "confidence.json", CONFIDENCE_FORMAT, CONFIDENCE_VERSION)

    def plane(name: str, channels: int) -> np.ndarray:
        path = folder / name
        if not path.exists():
            raise FileFormatError(path, "", "is missing (confidence.json names it)")
        img = read_exr(path)
        want = shape or img.shape[:2]
        if img.shape[:2] != tuple(want) or (channels > 1 and (img.ndim != 3 or img.shape[2] != channels)):
            raise FileFormatError(path, "", f"has shape {img.shape}, expected {tuple(want)} x {channels}")
        if not np.all(np.isfinite(img)) or np.any(img < 0):
            raise FileFormatError(path, "", "must hold finite standard deviations >= 0")
        return img.astype(np.float32)

    normal = plane("normal_std.exr", 1)
    shape = shape or normal.shape
    alpha = plane("alpha_log_std.exr", 3)
    return ConfidenceMaps(normal, plane("tangent_std.exr", 1), alpha[..., 0], alpha[..., 1], meta)


def summary_text(conf: ConfidenceMaps, mask: np.ndarray | None = None) -> str:
    """One line for people: the median uncertainty of the normal and the roughness over ``mask``
    (the maps' mask; every texel without one), and the share of texels whose roughness the
    photographs leave undetermined (UNDETERMINED_LOG_ALPHA)."""
    sel = np.ones(conf.shape, bool) if mask is None else np.asarray(mask, bool)
    if not sel.any():
        return "confidence: no texel to summarise"
    log_alpha = np.maximum(conf.log_alpha_x_std, conf.log_alpha_y_std)[sel]
    normal = float(np.median(conf.normal_std_deg[sel]))
    factor = float(np.exp(np.median(log_alpha)))
    undetermined = float(np.mean(log_alpha > UNDETERMINED_LOG_ALPHA)) * 100
    text = f"confidence (medians): normal ±{normal:.2g}°, roughness within a factor {factor:.2g}"
    if undetermined >= 1:
        text += (f"; the photographs leave the roughness undetermined (beyond a factor "
                 f"{np.exp(UNDETERMINED_LOG_ALPHA):.2f}) on {undetermined:.0f} % of the texels "
                 "— see alpha_log_std.png")
    return text
