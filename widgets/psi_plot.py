"""Angular profiles Ψ(cos θ) of a few LEDs (pyqtgraph): fitted, nominal and, when known, true.

Each LED gets one colour: its fitted Ψ solid, its true Ψ (virtual rig) dotted in the same
colour; the nominal Ψ of the rig file is a grey dashed line. Curves span only the cosines the
calibration photographs saw for that LED: Ψ outside them is not measured.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import pyqtgraph as pg
from PySide6.QtCore import Qt
from PySide6.QtWidgets import QLabel, QVBoxLayout, QWidget

COLOURS = ((90, 170, 255), (255, 150, 60), (120, 220, 120), (230, 90, 200), (240, 220, 80),
           (80, 220, 220), (255, 110, 110), (180, 150, 255))
NOMINAL = (170, 170, 170)


class PsiPlot(QWidget):
    """``set_curves`` draws ``PsiCurve``-like objects (led, cos_theta, fitted, nominal, true)."""

    def __init__(self, parent: QWidget | None = None) -> None:
        super().__init__(parent)
        self.plot = pg.PlotWidget()
        self.plot.setLabel("bottom", "cos θ from the LED normal")
        self.plot.setLabel("left", "Ψ")
        for axis in ("bottom", "left"):
            self.plot.getAxis(axis).enableAutoSIPrefix(False)  # cosines, not "x0.001"
        self.plot.showGrid(x=True, y=True, alpha=0.3)
        self.plot.setToolTip("Ψ(cos θ) of a few calibrated LEDs over the angles their photographs saw: "
                             "fitted (solid), true (dotted, virtual rig), nominal (grey dashed)")
        # the key is a label under the plot: pyqtgraph's legend covers the curves in a low plot
        self.key = QLabel("")
        self.key.setWordWrap(True)
        self.items: list[Any] = []
        layout = QVBoxLayout(self)
        layout.setContentsMargins(0, 0, 0, 0)
        layout.addWidget(self.plot, 1)
        layout.addWidget(self.key)

    def clear(self) -> None:
        for item in self.items:
            self.plot.removeItem(item)
        self.items.clear()
        self.key.setText("")

    def set_curves(self, curves: Sequence[Any]) -> None:
        self.clear()
        names = []
        for i, c in enumerate(curves):
            colour = COLOURS[i % len(COLOURS)]
            self.items.append(self.plot.plot(c.cos_theta, c.fitted, pen=pg.mkPen(colour, width=2)))
            if c.true is not None:
                self.items.append(self.plot.plot(c.cos_theta, c.true, pen=pg.mkPen(
                    colour, width=1, style=Qt.PenStyle.DotLine)))
            self.items.append(self.plot.plot(c.cos_theta, c.nominal, pen=pg.mkPen(
                NOMINAL, width=1, style=Qt.PenStyle.DashLine)))
            names.append("<span style='color:#{:02x}{:02x}{:02x}'>■</span>&nbsp;LED&nbsp;{}".format(
                *colour, c.led))
        if names:
            true = "dotted true (virtual rig), " if any(c.true is not None for c in curves) else ""
            self.key.setText(f"{' '.join(names)} — solid fitted, {true}grey dashed nominal")
        self.plot.enableAutoRange(x=True)
        self.plot.setYRange(0.0, 1.05)  # Ψ from 0; the nominal uniform Ψ = 1 not on the frame's edge
