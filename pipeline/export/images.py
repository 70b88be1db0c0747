"""PNG texture files for export: 8 or 16 bits per channel, written atomically, read back exactly.

OpenCV stores channels as BGR(A); these helpers take and return RGB(A) in [0, 1] floats,
quantised to the nearest code value (round, not truncate).
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from pipeline.errors import LumistageError


def quantise(values01: np.ndarray, bits: int) -> np.ndarray:
    """[0, 1] floats to uint8 / uint16 code values."""
    if bits not in (8, 16):
        raise LumistageError(f"PNG bit depth must be 8 or 16, got {bits}")
    top = (1 << bits) - 1
    codes = np.round(np.clip(np.asarray(values01, dtype=np.float64), 0.0, 1.0) * top)
    return codes.astype(np.uint8 if bits == 8 else np.uint16)


def encode_png(values01: np.ndarray, bits: int) -> bytes:
    """PNG bytes of (H, W), (H, W, 3) or (H, W, 4) values in [0, 1]."""
    import cv2

    arr = quantise(values01, bits)
    if arr.ndim == 3 and arr.shape[2] == 3:
        arr = arr[..., ::-1]
    elif arr.ndim == 3 and arr.shape[2] == 4:
        arr = arr[..., [2, 1, 0, 3]]
    elif arr.ndim != 2:
        raise LumistageError(f"cannot encode a PNG of shape {arr.shape}")
    ok, buf = cv2.imencode(".png", np.ascontiguousarray(arr))
    if not ok:
        raise LumistageError("could not encode PNG")
    return buf.tobytes()


def write_bytes_atomic(path: Path, data: bytes) -> None:
    """Write through a temporary file in the same folder, then rename."""
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        with open(tmp, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def write_png(path: Path, values01: np.ndarray, bits: int) -> None:
    write_bytes_atomic(Path(path), encode_png(values01, bits))


def decode_png(data: bytes, where: str) -> np.ndarray:
    """PNG bytes to float64 RGB(A) or grey in [0, 1]; a bad image names ``where``."""
    import cv2

    arr = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), cv2.IMREAD_UNCHANGED)
    if arr is None:
        raise LumistageError(f"{where}: not a readable PNG image")
    top = 65535.0 if arr.dtype == np.uint16 else 255.0
    if arr.ndim == 3 and arr.shape[2] == 3:
        arr = arr[..., ::-1]
    elif arr.ndim == 3 and arr.shape[2] == 4:
        arr = arr[..., [2, 1, 0, 3]]
    return arr.astype(np.float64) / top


def read_png(path: Path) -> np.ndarray:
    path = Path(path)
    if not path.exists():
        raise LumistageError(f"{path}: texture not found")
    return decode_png(path.read_bytes(), str(path))
