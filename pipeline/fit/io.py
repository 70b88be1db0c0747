"""The fit parameters file (format ``lumistage-fit-params`` version 1): an .npz of FitResult.

Arrays: normal (N, 3), tangent (N, 3), alpha_x (N,), alpha_y (N,), rho_d (N, 3),
rho_s (N, 3), residual (N,), flags (N,) uint32, iterations (N,) int32, plus the scalars
format, version, rig_name, rig_hash. Written atomically; read (without pickle) through
``load_params``, which checks every field.
"""

from __future__ import annotations

import os
import zipfile
from pathlib import Path

import numpy as np

from pipeline.errors import FileFormatError, LumistageError
from pipeline.fit.fitter import FitResult

PARAMS_FORMAT = "lumistage-fit-params"
PARAMS_VERSION = 1
_SHAPES = {"normal": 3, "tangent": 3, "alpha_x": 0, "alpha_y": 0, "rho_d": 3, "rho_s": 3,
           "residual": 0, "flags": 0, "iterations": 0}


def save_params(result: FitResult, path: str | Path, rig_name: str = "", rig_hash: str = "") -> Path:
    path = Path(path)
    tmp = path.with_name(f".{path.stem}.tmp.npz")
    try:
        np.savez_compressed(tmp, format=np.array(PARAMS_FORMAT), version=np.array(PARAMS_VERSION),
                            rig_name=np.array(rig_name), rig_hash=np.array(rig_hash),
                            **result.arrays())
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()
    return path


def load_params(path: str | Path) -> tuple[FitResult, dict[str, str]]:
    """The FitResult and {rig_name, rig_hash} of a params file; a bad file names the field."""
    path = Path(path)
    if not path.exists():
        raise LumistageError(f"{path}: file not found")
    try:
        with np.load(path, allow_pickle=False) as z:
            data = {k: z[k] for k in z.files}
    except (zipfile.BadZipFile, ValueError, OSError) as exc:
        raise FileFormatError(path, "", f"not an .npz file ({exc})") from None
    if str(data.get("format", "")) != PARAMS_FORMAT:
        raise FileFormatError(path, "format", f"must be {PARAMS_FORMAT!r}")
    if "version" not in data or int(data["version"]) != PARAMS_VERSION:
        raise FileFormatError(path, "version", f"{data.get('version')!r} is not supported")
    n = None
    arrays = {}
    for name, width in _SHAPES.items():
        if name not in data:
            raise FileFormatError(path, name, "is missing")
        a = data[name]
        n = a.shape[0] if n is None and a.ndim else n
        want = (n, width) if width else (n,)
        if a.shape != want:
            raise FileFormatError(path, name, f"has shape {a.shape}, expected {want}")
        if a.dtype.kind == "f" and not np.all(np.isfinite(a)):
            raise FileFormatError(path, name, "contains NaN or infinite values")
        arrays[name] = a
    arrays["flags"] = arrays["flags"].astype(np.uint32)
    meta = {"rig_name": str(data.get("rig_name", "")), "rig_hash": str(data.get("rig_hash", ""))}
    return FitResult(**arrays), meta
