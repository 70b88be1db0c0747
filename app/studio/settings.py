"""Remembered settings (QSettings, INI format): last rig, device URL, exposure, recent sessions.

The store is the per-user ``Lumistage/studio.ini``; ``LUMISTAGE_SETTINGS`` names another
file (the tests point it at a temporary one). Every key has a default and a type here, so a
damaged or old settings file never breaks the studio: a bad value falls back to its default.
The file carries ``format = lumistage-studio-settings`` and ``version``.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

from PySide6.QtCore import QSettings

SETTINGS_FORMAT = "lumistage-studio-settings"
SETTINGS_VERSION = 1
MAX_RECENT = 8

DEFAULTS: dict[str, Any] = {
    "rig": "mini",
    "device_url": "virtual",
    "camera": "virtual:glossy-checker",
    "model": "mini-16",
    "exposure_ms": 10.0,
    "brackets": 2,
    "validation_photos": 8,  # held-out photographs a new capture adds (docs/validation.md)
    "sessions_root": str(Path.home() / "lumistage-sessions"),
    # Reconstruct on a Dask cluster (docs/distributed.md): its scheduler address ("" = this PC)
    # and, for a tls:// one, PEM files ("" = Dask's own configuration)
    "cluster_address": "",
    "cluster_tls_ca_file": "",
    "cluster_tls_cert": "",
    "cluster_tls_key": "",
    # LED geometry calibration on the virtual rig (Calibrate step): a small LED subset, so the run
    # takes well under a minute, and the true rig the virtual devices have (docs/calibration.md)
    "led_geometry_every": 40,
    "led_geometry_true_rig": "perturbed:0",
    "geometry": b"",
    "window_state": b"",
}


class Settings:
    """Typed access to the studio's QSettings."""

    def __init__(self, path: str | os.PathLike[str] | None = None) -> None:
        path = path or os.environ.get("LUMISTAGE_SETTINGS")
        if path:
            self.qs = QSettings(str(path), QSettings.Format.IniFormat)
        else:
            self.qs = QSettings(QSettings.Format.IniFormat, QSettings.Scope.UserScope,
                                "Lumistage", "studio")
        if self.qs.value("format") != SETTINGS_FORMAT:
            self.qs.setValue("format", SETTINGS_FORMAT)
            self.qs.setValue("version", SETTINGS_VERSION)

    @property
    def file(self) -> str:
        return self.qs.fileName()

    def get(self, key: str) -> Any:
        default = DEFAULTS[key]
        value = self.qs.value(key, default)
        try:
            if isinstance(default, bool):
                return value in (True, "true", "1", 1)
            if isinstance(default, bytes):
                return bytes(value) if value else b""
            return type(default)(value)
        except (TypeError, ValueError):
            return default

    def set(self, key: str, value: Any) -> None:
        if key not in DEFAULTS:
            raise KeyError(f"unknown setting {key!r}")
        self.qs.setValue(key, value)

    def recent_sessions(self) -> list[str]:
        value = self.qs.value("recent_sessions", [])
        if isinstance(value, str):
            value = [value]
        return [str(v) for v in (value or []) if v][:MAX_RECENT]

    def add_recent_session(self, folder: str | os.PathLike[str]) -> list[str]:
        folder = str(Path(folder).resolve())
        items = [folder] + [f for f in self.recent_sessions() if f != folder]
        self.qs.setValue("recent_sessions", items[:MAX_RECENT])
        return items[:MAX_RECENT]

    def sync(self) -> None:
        self.qs.sync()
