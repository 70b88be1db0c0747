"""Browse a stack of linear HDR photographs (one per pattern): slider, exposure, pixel read-out.

Items are (label, image) where image is an (H, W, 3) float array or a callable returning one
(so a session's EXR files are read only when shown). Display is sRGB-encoded linear values
times the exposure; the read-out shows the linear value under the mouse.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
from PySide6.QtCore import Qt, Signal
from PySide6.QtWidgets import QDoubleSpinBox, QHBoxLayout, QLabel, QSlider, QVBoxLayout, QWidget

from widgets._qimage import linear_to_srgb8, rgb_to_qimage
from widgets.image_canvas import ImageCanvas
from widgets.steady_label import SteadyLabel

ImageSource = np.ndarray | Callable[[], np.ndarray]


class ImageStackView(QWidget):
    current_changed = Signal(int)

    def __init__(self, parent: QWidget | None = None, placeholder: str = "no photographs yet") -> None:
        super().__init__(parent)
        self.items: list[tuple[str, ImageSource]] = []
        self._cache: dict[int, np.ndarray] = {}
        self.canvas = ImageCanvas(placeholder=placeholder)
        self.slider = QSlider(Qt.Orientation.Horizontal)
        self.slider.setRange(0, 0)
        self.slider.setEnabled(False)
        self.slider.setToolTip("Browse the photographs (arrow keys step one)")
        self.exposure = QDoubleSpinBox()
        self.exposure.setRange(1e-3, 1e4)
        self.exposure.setDecimals(3)
        self.exposure.setValue(1.0)
        self.exposure.setToolTip("Display gain applied to the linear values before sRGB encoding")
        # wraps, so the photograph's line never widens the window; a new photograph's caption
        # repaints without relaying the window out (widgets/steady_label.py)
        self.label = SteadyLabel("")
        self.readout = QLabel("")
        self.readout.setWordWrap(True)
        self.readout.setTextInteractionFlags(Qt.TextInteractionFlag.TextSelectableByMouse)
        row = QHBoxLayout()
        row.addWidget(self.slider, 1)
        row.addWidget(QLabel("display gain"))
        row.addWidget(self.exposure)
        layout = QVBoxLayout(self)
        layout.setContentsMargins(0, 0, 0, 0)
        layout.addWidget(self.canvas, 1)
        layout.addLayout(row)
        layout.addWidget(self.label)
        layout.addWidget(self.readout)
        self.slider.valueChanged.connect(self._show)
        self.exposure.valueChanged.connect(lambda _v: self._show(self.slider.value()))
        self.canvas.hovered.connect(self._hover)

    def clear(self) -> None:
        self.items = []
        self._cache.clear()
        self.slider.setRange(0, 0)
        self.slider.setEnabled(False)
        self.canvas.set_image(None)
        self.label.setText("")

    def set_items(self, items: list[tuple[str, ImageSource]], auto_gain: bool = True) -> None:
        self.clear()
        for label, src in items:
            self.append(label, src, show=False)
        if self.items:
            if auto_gain:
                self.auto_gain(0)
            self._show(0)

    def append(self, label: str, source: ImageSource, show: bool = True,
               preloaded: np.ndarray | None = None) -> None:
        """``preloaded``: the image ``source`` gives, already read (it is cached, not read again)."""
        self.items.append((label, source))
        if preloaded is not None:
            self._remember(len(self.items) - 1, np.asarray(preloaded, dtype=np.float32))
        self.slider.setEnabled(True)
        self.slider.setRange(0, len(self.items) - 1)
        if show:
            if len(self.items) == 1:
                self.auto_gain(0)
            self.slider.setValue(len(self.items) - 1)
            self._show(len(self.items) - 1)

    def image(self, index: int) -> np.ndarray:
        if index not in self._cache:
            src = self.items[index][1]
            self._remember(index, np.asarray(src() if callable(src) else src, dtype=np.float32))
        return self._cache[index]

    def _remember(self, index: int, img: np.ndarray) -> None:
        if len(self._cache) > 16:
            self._cache.pop(next(iter(self._cache)))
        self._cache[index] = img

    def auto_gain(self, index: int) -> None:
        """Gain that puts the 99th percentile of an image at display white."""
        img = self.image(index)
        p99 = float(np.percentile(img, 99)) if img.size else 0.0
        if p99 > 0:
            self.exposure.setValue(min(1e4, max(1e-3, 1.0 / p99)))

    def current(self) -> int:
        return self.slider.value()

    def _show(self, index: int) -> None:
        if not self.items:
            return
        img = self.image(index)
        self.canvas.set_image(rgb_to_qimage(linear_to_srgb8(img, self.exposure.value())))
        h, w = img.shape[:2]
        self.label.setText(f"{index + 1} / {len(self.items)}: {self.items[index][0]} — {w} x {h}, "
                           f"linear mean {float(img.mean()):.4g}, max {float(img.max()):.4g}")
        self.current_changed.emit(index)

    def _hover(self, row: int, col: int) -> None:
        if row < 0 or not self.items:
            self.readout.setText("")
            return
        v = self.image(self.slider.value())[row, col]
        self.readout.setText(f"pixel (row {row}, column {col}): linear RGB "
                             + ", ".join(f"{x:.4g}" for x in np.atleast_1d(v)))
