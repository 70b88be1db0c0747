"""A picture scaled to fit, aspect kept, that reports which pixel the mouse is over."""

from __future__ import annotations

from PySide6.QtCore import QPoint, QRect, QSize, Qt, Signal
from PySide6.QtGui import QColor, QImage, QMouseEvent, QPainter, QPaintEvent
from PySide6.QtWidgets import QSizePolicy, QWidget


class ImageCanvas(QWidget):
    hovered = Signal(int, int)  # row, column; -1, -1 off the image

    def __init__(self, parent: QWidget | None = None, placeholder: str = "no image") -> None:
        super().__init__(parent)
        self.setMouseTracking(True)
        self.setSizePolicy(QSizePolicy.Policy.Expanding, QSizePolicy.Policy.Expanding)
        self.image: QImage | None = None
        self.placeholder = placeholder

    def set_image(self, image: QImage | None) -> None:
        self.image = image
        self.update()

    def set_placeholder(self, text: str) -> None:
        self.placeholder = text
        self.update()

    def sizeHint(self) -> QSize:
        return QSize(360, 300)

    def minimumSizeHint(self) -> QSize:
        return QSize(120, 100)

    def target(self) -> QRect:
        iw, ih = self.image.width(), self.image.height()
        k = min(self.width() / iw, self.height() / ih)
        w, h = max(1, int(iw * k)), max(1, int(ih * k))
        return QRect((self.width() - w) // 2, (self.height() - h) // 2, w, h)

    def pixel_at(self, pos: QPoint) -> tuple[int, int]:
        if self.image is None:
            return -1, -1
        t = self.target()
        col = int((pos.x() - t.x()) * self.image.width() / t.width())
        row = int((pos.y() - t.y()) * self.image.height() / t.height())
        if 0 <= row < self.image.height() and 0 <= col < self.image.width():
            return row, col
        return -1, -1

    def paintEvent(self, event: QPaintEvent) -> None:
        p = QPainter(self)
        p.fillRect(self.rect(), QColor(30, 30, 30))
        if self.image is None:
            p.setPen(QColor(190, 190, 190))
            p.drawText(self.rect().adjusted(8, 8, -8, -8),
                       Qt.AlignmentFlag.AlignCenter | Qt.TextFlag.TextWordWrap, self.placeholder)
        else:
            p.drawImage(self.target(), self.image)
        p.end()

    def mouseMoveEvent(self, event: QMouseEvent) -> None:
        self.hovered.emit(*self.pixel_at(event.position().toPoint()))
