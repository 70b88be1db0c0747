"""PNG texture files for export: 8 or 16 bits per channel, written atomically, read back exactly.

OpenCV stores channels as BGR(A); these helpers take and return RGB(A) in [0, 1] floats,
quantised to the nearest code value (round, not truncate).
"""

from __future__ import annotations

import os
import shutil
from collections.abc import Callable
from pathlib import Path

import numpy as np

from pipeline.errors import LumistageError
from pipeline.fileio import commit_files, fresh_staging, staging_path, temp_suffix, write_errors_named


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
    """Write through a temporary file in the same folder (named after this process, so a later
    export can remove it if this one is killed), then rename."""
    tmp = path.with_name(f".{path.name}{temp_suffix()}")
    try:
        with open(tmp, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except OSError as exc:
        tmp.unlink(missing_ok=True)
        if exc.filename in (None, str(tmp)):  # a failed write or fsync names no file: name the one meant
            exc.filename, exc.filename2 = str(path), None
        raise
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


def write_file_set(main: Path, files: dict[str, bytes | Callable[[Path], None]],
                   obsolete: tuple[str, ...] = ()) -> None:
    """Write ``files`` (bytes, or a function writing the path it is given) into a staging folder
    beside ``main``, then move them in, ``main`` last (pipeline.fileio.commit_files)."""
    staged = staging_path(main)
    try:
        with write_errors_named(main, {staged: main.parent}):
            fresh_staging(main)
            for fname, data in files.items():
                if isinstance(data, bytes):
                    write_bytes_atomic(staged / fname, data)
                else:
                    data(staged / fname)
            commit_files(staged, main.parent, main.name, obsolete)
    except BaseException:
        shutil.rmtree(staged, ignore_errors=True)  # frees the space a full disk needs
        raise
