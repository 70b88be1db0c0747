"""Small file helpers of the acquisition package: atomic JSON writes, SHA-256, UTC stamps."""

from __future__ import annotations

import hashlib
import json
import os
import tempfile
import time
from pathlib import Path
from typing import Any

from pipeline.errors import FileFormatError, LumistageError


def sha256_file(path: str | Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def utc_now() -> str:
    t = time.time()
    return time.strftime("%Y-%m-%dT%H:%M:%S", time.gmtime(t)) + f".{int(t % 1 * 1000):03d}Z"


def atomic_write_text(path: str | Path, text: str) -> None:
    """Write to a temporary file in the same folder, fsync, then rename over ``path``."""
    path = Path(path)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as f:
            f.write(text)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def atomic_write_json(path: str | Path, doc: Any) -> None:
    atomic_write_text(path, json.dumps(doc, indent=1) + "\n")


def read_json(path: str | Path, fmt: str, max_version: int) -> dict[str, Any]:
    """A JSON document whose ``format`` is ``fmt`` and ``version`` <= ``max_version``."""
    path = Path(path)
    try:
        doc = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise LumistageError(f"{path}: file not found") from None
    except json.JSONDecodeError as exc:
        raise FileFormatError(path, f"line {exc.lineno} column {exc.colno}", exc.msg) from None
    except (OSError, UnicodeDecodeError) as exc:
        raise LumistageError(f"{path}: cannot read: {exc}") from None
    if not isinstance(doc, dict):
        raise FileFormatError(path, "", "must be a JSON object")
    if doc.get("format") != fmt:
        raise FileFormatError(path, "format", f"must be {fmt!r}, got {doc.get('format')!r}")
    version = doc.get("version")
    if not isinstance(version, int) or isinstance(version, bool) or not 1 <= version <= max_version:
        raise FileFormatError(path, "version",
                              f"{version!r} is not supported (this build reads 1..{max_version})")
    return doc


def field(doc: dict[str, Any], path: str | Path, name: str, kind: type | tuple[type, ...]) -> Any:
    """``doc[a][b]`` for ``name = "a.b"``, type-checked; errors name the file and field."""
    cur: Any = doc
    for part in name.split("."):
        if not isinstance(cur, dict) or part not in cur:
            raise FileFormatError(path, name, "is missing")
        cur = cur[part]
    if (isinstance(cur, bool) and kind is not bool) or not isinstance(cur, kind):
        want = kind.__name__ if isinstance(kind, type) else " or ".join(k.__name__ for k in kind)
        raise FileFormatError(path, name, f"must be {want}, got {type(cur).__name__}")
    return cur
