"""A word-wrapped plain-text label whose text changes often without a layout pass each time.

``QLabel.setText`` always asks the layouts above it to recompute; in the studio that is the
whole window (every step's page of the stacked panels answers height-for-width), which the
self-test's profile caught at about 20 ms of GUI-thread time per captured photograph, once per
new caption. This label paints its own text, wrapped as a QLabel wraps it, and asks for a new
layout only when the height its lines need at its width changes. ``text()`` is what is painted,
so the layout check (``app.studio.layout_check``) measures it like any QLabel.
"""

from __future__ import annotations

from PySide6.QtCore import QRect, QSize, Qt
from PySide6.QtGui import QFontMetrics, QPainter, QPaintEvent
from PySide6.QtWidgets import QLabel, QSizePolicy, QWidget


class SteadyLabel(QLabel):
    """Plain, word-wrapped text; ``setText`` repaints, and relayouts only when the height changes."""

    def __init__(self, text: str = "", parent: QWidget | None = None) -> None:
        super().__init__("", parent)  # QLabel's own text stays empty: this class paints
        self.setWordWrap(True)
        self.setTextFormat(Qt.TextFormat.PlainText)
        policy = QSizePolicy(QSizePolicy.Policy.Preferred, QSizePolicy.Policy.Preferred)
        policy.setHeightForWidth(True)
        self.setSizePolicy(policy)
        self._text = text
        self._heights: dict[tuple[int, str, str], int] = {}

    def text(self) -> str:
        return self._text

    def setText(self, text: str) -> None:
        if text == self._text:
            return
        before = self.heightForWidth(self.width())
        self._text = text
        if self.heightForWidth(self.width()) != before:
            self.updateGeometry()
        self.update()

    def clear(self) -> None:
        self.setText("")

    def _flags(self) -> int:
        return int(Qt.TextFlag.TextWordWrap) | int(self.alignment())

    def _extra(self) -> tuple[int, int]:
        """Frame and margins around the text, (horizontal, vertical)."""
        m = self.contentsMargins()
        return m.left() + m.right() + 2 * self.margin(), m.top() + m.bottom() + 2 * self.margin()

    def hasHeightForWidth(self) -> bool:
        return True

    def heightForWidth(self, width: int) -> int:
        # layouts ask this several times per pass: the last answers are kept
        key = (width, self._text, self.font().key())
        height = self._heights.get(key)
        if height is None:
            if len(self._heights) > 64:
                self._heights.clear()
            dx, dy = self._extra()
            fm = QFontMetrics(self.font())
            lines = fm.boundingRect(QRect(0, 0, max(1, width - dx), 100000), self._flags(), self._text)
            height = (lines.height() if self._text else 0) + dy
            self._heights[key] = height
        return height

    def sizeHint(self) -> QSize:
        dx, _ = self._extra()
        fm = QFontMetrics(self.font())
        width = min(fm.horizontalAdvance(self._text), 80 * fm.averageCharWidth()) + dx
        return QSize(width, self.heightForWidth(max(width, self.width())))

    def minimumSizeHint(self) -> QSize:
        dx, _ = self._extra()
        fm = QFontMetrics(self.font())
        words = self._text.split()
        width = max((fm.horizontalAdvance(w) for w in words), default=0) + dx
        return QSize(width, self.heightForWidth(max(width, 1)))

    def changeEvent(self, event) -> None:
        super().changeEvent(event)
        if hasattr(self, "_heights"):  # a new font or style: measure again
            self._heights.clear()
            self.updateGeometry()

    def resizeEvent(self, event) -> None:
        super().resizeEvent(event)
        if self.height() < self.heightForWidth(self.width()):
            self.updateGeometry()  # narrower: more lines than the layout gave room for

    def paintEvent(self, event: QPaintEvent) -> None:
        super().paintEvent(event)  # the frame, if any
        painter = QPainter(self)
        painter.setPen(self.palette().color(self.foregroundRole()))
        m = self.margin()
        painter.drawText(self.contentsRect().adjusted(m, m, -m, -m), self._flags(), self._text)
        painter.end()  # not left to the garbage collector: Qt warns (and can crash) otherwise
