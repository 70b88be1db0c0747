"""Float OpenEXR images: the one place Lumistage reads and writes .exr.

Images are linear float32. A (H, W) array is one channel ``Y``; (H, W, 3) is ``R, G, B``;
other channel counts are stored as ``C0, C1, ...``. Writes are atomic: a temporary file
in the same folder, flushed, then renamed, so a crash never leaves half an image.

The file's bytes are encoded in memory and written by Python, not by OpenEXR: OpenEXR
reports a full disk only as a RuntimeError (and a small image not at all, its final flush
failing unseen), while a Python write raises ``OSError`` with the errno, which
``ImageWriteError`` keeps so that callers can say "the disk is full".
"""

from __future__ import annotations

import errno
import hashlib
import io
import os
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

from pipeline.errors import LumistageError
from pipeline.fileio import atomic_write_bytes


class ImageWriteError(LumistageError, OSError):
    """The operating system refused to store an image: ``errno`` says why (``ENOSPC``: disk full)."""

    def __str__(self) -> str:
        return f"{self.filename}: could not write: {self.strerror}"


def _channel_names(channels: int) -> list[str]:
    if channels == 1:
        return ["Y"]
    if channels == 3:
        return ["R", "G", "B"]
    return [f"C{i}" for i in range(channels)]


def write_exr(path: str | Path, image: np.ndarray, attributes: dict[str, Any] | None = None
              ) -> None:
    """Write float32 (H, W) or (H, W, C) to ``path`` atomically, ZIP-compressed.

    Raises ``ImageWriteError`` (an ``OSError`` with its errno) when the file cannot be stored.
    """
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
    try:
        data = _encode(OpenEXR.File(header, channels), path)
        atomic_write_bytes(path, data)
    except OSError as exc:
        raise ImageWriteError(exc.errno, exc.strerror or str(exc), str(path)) from exc
    except LumistageError:
        raise
    except Exception as exc:
        raise LumistageError(f"{path}: could not write OpenEXR: {exc}") from None


def _encode(exr: Any, path: Path) -> bytes:
    """The bytes of an OpenEXR file, made in memory (OpenEXR 3.5 writes to streams)."""
    buf = io.BytesIO()
    try:
        exr.write(buf)
    except TypeError:  # older bindings write to a file name only
        return _encode_via_scratch_file(exr, path)
    return buf.getvalue()


def _encode_via_scratch_file(exr: Any, path: Path) -> bytes:
    """Let OpenEXR write a scratch file next to ``path`` and read it back, checked."""
    import OpenEXR

    fd, scratch = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    os.close(fd)
    try:
        try:
            exr.write(scratch)
        except RuntimeError as exc:  # OpenEXR names the errno only in its message
            if os.strerror(errno.ENOSPC) in str(exc):
                raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(path)) from exc
            raise
        try:  # a failed final flush goes unreported: decode what landed on disk
            OpenEXR.File(scratch, separate_channels=True)
        except Exception:
            raise LumistageError(f"{path}: could not write OpenEXR: the file came out incomplete "
                                 "(is the disk full?)") from None
        return Path(scratch).read_bytes()
    finally:
        Path(scratch).unlink(missing_ok=True)


def read_exr(path: str | Path) -> np.ndarray:
    """Read an OpenEXR as float32 (H, W) for one channel or (H, W, C) in R, G, B order."""
    return read_exr_hashed(path)[0]


def read_exr_hashed(path: str | Path) -> tuple[np.ndarray, str]:
    """``read_exr`` and the SHA-256 of the bytes decoded: the file is read once for both."""
    path = Path(path)
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        raise LumistageError(f"{path}: image not found") from None
    except OSError as exc:
        raise LumistageError(f"{path}: cannot read: {exc.strerror or exc}") from None
    return _decode(data, path), hashlib.sha256(data).hexdigest()


def _decode(data: bytes, path: Path) -> np.ndarray:
    import OpenEXR

    try:
        try:
            f = OpenEXR.File(io.BytesIO(data), separate_channels=True)
        except TypeError:  # older bindings read from a file name only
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
