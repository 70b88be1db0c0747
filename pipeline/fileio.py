"""File helpers every stage shares: atomic writes, validated JSON documents, SHA-256, UTC stamps.

Every JSON file Lumistage reads goes through ``load_json_object`` (and ``check_format`` for
versioned documents), so a missing, malformed or foreign file always gives one line
naming the file and the field.
"""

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


def atomic_write_bytes(path: str | Path, data: bytes) -> None:
    """Write to a temporary file in the same folder, fsync, then rename over ``path``.

    A crash leaves either the old file or the new one, never half of one.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, 0o644)  # mkstemp makes 0600; sessions and models are shared files
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def atomic_write_text(path: str | Path, text: str) -> None:
    atomic_write_bytes(path, text.encode("utf-8"))


def atomic_write_json(path: str | Path, doc: Any) -> None:
    atomic_write_text(path, json.dumps(doc, indent=1) + "\n")


def load_json_object(path: str | Path, missing: str | None = None) -> dict[str, Any]:
    """A JSON object from ``path``; ``missing`` replaces the message for a file that is not there."""
    path = Path(path)
    try:
        doc = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise LumistageError(missing or f"{path}: file not found") from None
    except json.JSONDecodeError as exc:
        raise FileFormatError(path, f"line {exc.lineno} column {exc.colno}", exc.msg) from None
    except (OSError, UnicodeDecodeError) as exc:
        raise LumistageError(f"{path}: cannot read: {exc}") from None
    if not isinstance(doc, dict):
        raise FileFormatError(path, "", "must be a JSON object")
    return doc


def check_format(doc: dict[str, Any], path: str | Path, fmt: str, max_version: int) -> int:
    """Check ``format`` is ``fmt`` and ``version`` is 1..``max_version``; returns the version."""
    if doc.get("format") != fmt:
        raise FileFormatError(path, "format", f"must be {fmt!r}, got {doc.get('format')!r}")
    version = doc.get("version")
    if not isinstance(version, int) or isinstance(version, bool) or not 1 <= version <= max_version:
        raise FileFormatError(path, "version",
                              f"{version!r} is not supported (this build reads 1..{max_version})")
    return version


def read_json(path: str | Path, fmt: str, max_version: int, missing: str | None = None
              ) -> dict[str, Any]:
    """A JSON document whose ``format`` is ``fmt`` and ``version`` <= ``max_version``."""
    doc = load_json_object(path, missing)
    check_format(doc, path, fmt, max_version)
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
