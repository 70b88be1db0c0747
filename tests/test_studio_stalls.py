"""What keeps the GUI thread free: a caption that changes per photograph repaints without relaying
the window out (SteadyLabel); the preloaded objects frozen out of later full collections."""

from __future__ import annotations

from PySide6.QtCore import QEvent, QObject
from PySide6.QtWidgets import QLabel, QVBoxLayout, QWidget

from app.studio.layout_check import text_problems
from widgets.steady_label import SteadyLabel


class LayoutRequests(QObject):
    def __init__(self) -> None:
        super().__init__()
        self.count = 0

    def eventFilter(self, obj, event) -> bool:
        if event.type() == QEvent.Type.LayoutRequest:
            self.count += 1
        return False


def window_with(label: QLabel, qtbot) -> tuple[QWidget, LayoutRequests]:
    top = QWidget()
    QVBoxLayout(top).addWidget(label)
    qtbot.addWidget(top)
    top.resize(300, 200)
    top.show()
    qtbot.waitExposed(top)
    spy = LayoutRequests()
    top.installEventFilter(spy)
    return top, spy


def caption(k: int) -> str:
    return f"{k} / 16: pattern {k} of 16 (mini-16) — 64 x 51, linear mean 0.{k:04d}, max 1.{k:03d}"


def test_a_new_caption_of_the_same_height_asks_for_no_layout(qtbot, qapp):
    steady, plain = SteadyLabel(caption(1)), QLabel(caption(1))
    plain.setWordWrap(True)
    for label in (steady, plain):
        _top, spy = window_with(label, qtbot)
        qapp.processEvents()
        spy.count = 0
        for k in range(2, 10):
            label.setText(caption(k))
            qapp.processEvents()
        label.counted = spy.count
    assert plain.counted >= 8  # what a QLabel does: one window layout per caption
    assert steady.counted == 0
    assert steady.text() == caption(9)


def test_text_that_needs_more_lines_gets_them_and_fits(qtbot, qapp):
    label = SteadyLabel("short")
    top, spy = window_with(label, qtbot)
    qapp.processEvents()
    one_line = label.height()
    spy.count = 0
    label.setText(" ".join([caption(3)] * 4))  # several lines at 300 px
    qtbot.waitUntil(lambda: label.height() > one_line)
    assert spy.count >= 1
    assert text_problems(top) == []  # the layout check measures it as a QLabel: it fits
    top.resize(160, 400)  # narrower: still every line shown
    qtbot.waitUntil(lambda: text_problems(top) == [])
    assert label.height() >= label.heightForWidth(label.width())


def test_the_preload_leaves_nothing_for_a_long_full_collection(qapp, monkeypatch):
    # what the splash preloads is collected once and frozen: a later full collection on the GUI
    # thread walks only what the studio made since (76-372 ms for all of it, docs/studio.md)
    import gc

    from app.studio import application, main_window

    monkeypatch.setattr(main_window, "preload", lambda say: say("nothing to load in this test"))
    monkeypatch.setattr(gc, "freeze", lambda: frozen.append(len(gc.get_objects())))
    frozen: list[int] = []
    application.preload_with_splash(qapp)
    assert len(frozen) == 1 and frozen[0] > 0
