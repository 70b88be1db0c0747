"""What the studio currently has open: rig, device, model, session, maps, and each step's state.

Panels read and change this one object and react to its signals; no panel talks to another.
The state of a step is one of ``StepState`` with a short note saying why (shown beside the
step in the step list), so a technician sees at a glance what is done and what needs work.
"""

from __future__ import annotations

import enum
import logging
from pathlib import Path
from typing import Any

import numpy as np
from PySide6.QtCore import QObject, Signal

log = logging.getLogger("lumistage.studio")


class Step(enum.Enum):
    RIG = "Rig"
    CALIBRATE = "Calibrate"
    PATTERNS = "Patterns"
    CAPTURE = "Capture"
    RECONSTRUCT = "Reconstruct"
    PREVIEW = "Preview"
    EXPORT = "Export"


STEPS = tuple(Step)


class StepState(enum.Enum):
    NOT_STARTED = "not started"
    RUNNING = "running"
    DONE = "done"
    ATTENTION = "needs attention"


class StudioState(QObject):
    """The open rig, device connection, model, session and maps, with change signals."""

    step_changed = Signal(object, object, str)  # Step, StepState, note
    rig_changed = Signal(object)  # Rig
    rig_requested = Signal(str)  # a rig file another step asks the Rig step to load (and reconnect)
    device_changed = Signal(object)  # client or None
    model_changed = Signal(object)  # LdaeModel or None
    session_changed = Signal(object)  # Path or None
    maps_changed = Signal(object)  # Path or None
    calibration_changed = Signal(object)  # Path or None
    device_patterns_changed = Signal()  # what the controller's pattern slots hold changed

    def __init__(self, parent: QObject | None = None) -> None:
        super().__init__(parent)
        self.rig: Any = None
        self.client: Any = None
        self.virtual: Any = None  # VirtualControllerHandle when the device is the virtual rig
        self.device_url: str = ""
        self.model: Any = None
        self.session_folder: Path | None = None
        self.maps_folder: Path | None = None
        self.calibration_path: Path | None = None
        # The 8-bit patterns known to be in the controller's slots 0..n-1 (None: unknown). Every
        # panel that writes slots says so here, so the Patterns mark follows the device.
        self.device_patterns: np.ndarray | None = None
        self.steps: dict[Step, tuple[StepState, str]] = {
            s: (StepState.NOT_STARTED, "") for s in STEPS}

    # -- steps -------------------------------------------------------------------------
    def set_step(self, step: Step, state: StepState, note: str = "") -> None:
        if self.steps.get(step) == (state, note):
            return
        self.steps[step] = (state, note)
        log.info("%s: %s%s", step.value, state.value, f" ({note})" if note else "")
        self.step_changed.emit(step, state, note)

    def step_state(self, step: Step) -> StepState:
        return self.steps[step][0]

    # -- the things that are open ------------------------------------------------------
    def set_rig(self, rig: Any) -> None:
        self.rig = rig
        self.rig_changed.emit(rig)

    def request_rig(self, name_or_path: str) -> None:
        """Ask the Rig step to switch to this rig (the Calibrate step's "Use this rig")."""
        self.rig_requested.emit(str(name_or_path))

    def set_device(self, client: Any, url: str = "", virtual: Any = None) -> None:
        self.client, self.device_url, self.virtual = client, url, virtual
        self.set_device_patterns(None)  # a (re)connected controller holds nothing we verified
        self.device_changed.emit(client)

    def set_device_patterns(self, patterns: np.ndarray | None) -> None:
        """The patterns now verified in slots 0..n-1 (None: unknown or overwritten)."""
        self.device_patterns = None if patterns is None else np.array(patterns, dtype=np.uint8)
        self.device_patterns_changed.emit()

    def note_slot_written(self, slot: int, values: np.ndarray) -> None:
        """One slot was overwritten (Show pattern, Preview): the set stays only if it is unchanged."""
        held = self.device_patterns
        if held is not None and slot < len(held) and not np.array_equal(held[slot], values):
            self.set_device_patterns(None)

    @property
    def patterns_uploaded(self) -> bool:
        """Whether the loaded model's patterns are what the controller holds."""
        held, model = self.device_patterns, self.model
        if held is None or model is None or self.client is None:
            return False
        return bool(np.array_equal(held, model.patterns_uint8()))

    def set_model(self, model: Any) -> None:
        self.model = model
        self.model_changed.emit(model)

    def set_session(self, folder: Path | None) -> None:
        self.session_folder = None if folder is None else Path(folder)
        self.session_changed.emit(self.session_folder)

    def set_maps(self, folder: Path | None) -> None:
        self.maps_folder = None if folder is None else Path(folder)
        self.maps_changed.emit(self.maps_folder)

    def set_calibration(self, path: Path | None) -> None:
        self.calibration_path = None if path is None else Path(path)
        self.calibration_changed.emit(self.calibration_path)

    @property
    def session_name(self) -> str:
        return self.session_folder.name if self.session_folder else "no session"

    def disconnect_device(self) -> None:
        """Close the client and stop the virtual controller (safe to call twice)."""
        client, virtual = self.client, self.virtual
        self.client = self.virtual = None
        if client is not None:
            try:
                client.all_off()
            except Exception as exc:  # the device may already be gone; closing must go on
                log.warning("could not switch the LEDs off: %s", exc)
            try:
                client.close()
            except Exception as exc:
                log.warning("closing the device: %s", exc)
        if virtual is not None:  # the controller process ends without the GUI thread waiting for it
            getattr(virtual, "stop_soon", virtual.stop)()
        self.set_device_patterns(None)
        self.device_changed.emit(None)
