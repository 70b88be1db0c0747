"""Whether the rig in use is nominal (a rig file as designed) or calibrated (per-LED values).

A rig file whose boards carry per-LED values (rig-file version 2) is what LED geometry
calibration writes; the Rig and Calibrate steps show which kind is in use, since a model is
trained for one rig hash and a calibrated rig needs its own.
"""

from __future__ import annotations

from typing import Any


def is_calibrated(rig: Any) -> bool:
    return bool(rig is not None and rig.summary()["per_led"])


def rig_kind_html(rig: Any) -> str:
    """One line for a label: the rig's name, nominal or calibrated, its file version and hash."""
    if rig is None:
        return "no rig loaded"
    s = rig.summary()
    kind = ("<b style='color:#2e8b57'>calibrated</b> (per-LED positions, normals, power, Ψ)"
            if s["per_led"] else "<b>nominal</b> (the rig file as designed)")
    return f"<b>{rig.name}</b> — {kind}; rig file version {s['version']}, hash {rig.hash[:12]}"
