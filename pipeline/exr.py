"""Float OpenEXR images: the one place Lumistage reads and writes .exr.

Images are linear float32. A (H, W) array is one channel ``Y``; (H, W, 3) is ``R, G, B``;
other channel counts are stored as ``C0, C1, ...``. Writes are atomic: a temporary file
in the same folder, flushed, then renamed, so a crash never leaves half an image.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import numpy as np

from pipeline.errors import LumistageError


def _channel_names(channels: int) -> list[str]:
    if channels == 1:
        return ["Y"]
    if channels == 3:
        return ["R", "G", "B"]
    return [f"C{i}" for i in range(channels)]


def write_exr(path: str | Path, image: np.ndarray, attributes: dict[str, Any] | None = None
              ) -> None:
    """Write float32 (H, W) or (H, W, C) to ``path`` atomically, ZIP-compressed."""
    import OpenEXR

    path = Path(path)
    arr = np.asarray(image, dtype=np.float32)
    if arr.ndim == 2:
        arr = arr[..., None]
    if arr.ndim != 3 or arr.shape[0] == 0 or arr.shape[1] == 0:
        raise LumistageError(f"{path}: cannot write an image of shape {np.shape(image)}")
    names = _channel_names(arr.shape[2])
    # OpenEXR.File replaces the arrays of the dict it is given: hand it fresh copies.
    channels = {n: np.ascontiguousarray(arr[..., i]).copy() for i, n in enumerate(names)}
    header: dict[str, Any] = {"compression": OpenEXR.ZIP_COMPRESSION,
                              "type": OpenEXR.scanlineimage}
    for key, value in (attributes or {}).items():
        header[key] = str(value)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        OpenEXR.File(header, channels).write(str(tmp))
        with open(tmp, "rb+") as fh:
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except OSError:
        tmp.unlink(missing_ok=True)
        raise
    except Exception as exc:
        tmp.unlink(missing_ok=True)
        raise LumistageError(f"{path}: could not write OpenEXR: {exc}") from None


def read_exr(path: str | Path) -> np.ndarray:
    """Read an OpenEXR as float32 (H, W) for one channel or (H, W, C) in R, G, B order."""
    import OpenEXR

    path = Path(path)
    if not path.exists():
        raise LumistageError(f"{path}: image not found")
    try:
        f = OpenEXR.File(str(path), separate_channels=True)
        channels = {name: np.asarray(ch.pixels, dtype=np.float32)
                    for name, ch in f.channels().items()}
    except Exception as exc:
        raise LumistageError(f"{path}: not a readable OpenEXR image ({exc})") from None
    if not channels:
        raise LumistageError(f"{path}: OpenEXR image has no channels")
    names = list(channels)
    for wanted in (["R", "G", "B"], ["Y"]):
        if all(n in channels for n in wanted):
            names = wanted
            break
    else:
        names = sorted(names, key=lambda n: (len(n), n))
    planes = [channels[n] for n in names]
    return planes[0] if len(planes) == 1 else np.stack(planes, axis=-1)


def read_exr_attributes(path: str | Path) -> dict[str, Any]:
    import OpenEXR

    try:
        return dict(OpenEXR.File(str(path), header_only=True).header())
    except Exception as exc:
        raise LumistageError(f"{path}: not a readable OpenEXR image ({exc})") from None
