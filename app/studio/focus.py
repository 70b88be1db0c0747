"""Keyboard focus stays off input fields when a pressed button is disabled by its own job.

Qt moves the focus of a widget that is disabled (or hidden) to the next one in the tab chain:
pressing Load model, Upload or Start capture put the cursor in the "patterns" box or the
"display gain" field, and the next keys typed changed a setting. The keeper parks the focus on
a harmless widget (the step list) instead, and gives it back to the button when the button is
enabled again, unless the user has put the focus somewhere else meanwhile.
"""

from __future__ import annotations

from PySide6.QtCore import QEvent, QObject
from PySide6.QtWidgets import QAbstractButton, QApplication, QWidget


class FocusKeeper(QObject):
    """Watches the application's focus changes for the window of ``park``."""

    def __init__(self, park: QWidget, parent: QObject | None = None) -> None:
        super().__init__(parent)
        self.park = park
        self.waiting: QAbstractButton | None = None
        self.attached = True
        QApplication.instance().focusChanged.connect(self._focus_changed)

    def _focus_changed(self, old: QWidget | None, new: QWidget | None) -> None:
        if not isinstance(old, QAbstractButton) or new is self.park:
            return
        if old.isEnabled() and old.isVisible():
            return  # the user moved on (Tab, a click): not ours to touch
        if old.window() is not self.park.window():
            return
        if old.isVisible():  # disabled while running: hand the focus back when it is enabled again
            self._wait_for(old)
        self.park.setFocus()

    def _wait_for(self, button: QAbstractButton) -> None:
        if self.waiting is not None:
            self.waiting.removeEventFilter(self)
        self.waiting = button
        button.installEventFilter(self)

    def eventFilter(self, obj: QObject, event: QEvent) -> bool:
        if obj is self.waiting and event.type() == QEvent.Type.EnabledChange and self.waiting.isEnabled():
            button, self.waiting = self.waiting, None
            button.removeEventFilter(self)
            if self.park.hasFocus() and button.isVisible():
                button.setFocus()
        return False

    def detach(self) -> None:
        """Stop watching (the window is closing; safe to call twice)."""
        if not self.attached:
            return
        self.attached = False
        QApplication.instance().focusChanged.disconnect(self._focus_changed)
        if self.waiting is not None:
            self.waiting.removeEventFilter(self)
            self.waiting = None
