"""widgets.page_stack: the step pages' stack answers height-for-width with its current page
only (QStackedLayout asks every page, which shaped all seven pages' wrapped text in each window
layout pass), and keeps the minimum size of all pages."""

from __future__ import annotations

from PySide6.QtWidgets import QLabel, QStackedWidget, QVBoxLayout, QWidget

from widgets.page_stack import PageStack

LONG = " ".join(["a word-wrapped line of a step page that needs many lines at a narrow width"] * 12)


class CountingLabel(QLabel):
    def __init__(self, text: str) -> None:
        super().__init__(text)
        self.setWordWrap(True)
        self.asked = 0

    def heightForWidth(self, width: int) -> int:
        self.asked += 1
        return super().heightForWidth(width)


def _page(text: str) -> tuple[QWidget, CountingLabel]:
    page = QWidget()
    label = CountingLabel(text)
    QVBoxLayout(page).addWidget(label)
    return page, label


def _in_window(stack: QWidget, qtbot) -> tuple[QWidget, QVBoxLayout]:
    """A widget whose layout holds the stack, as the studio's splitter does."""
    outer = QWidget()
    layout = QVBoxLayout(outer)
    layout.setContentsMargins(0, 0, 0, 0)
    layout.addWidget(stack)
    qtbot.addWidget(outer)
    return outer, layout


def _short_and_tall(stack: QWidget, qtbot) -> tuple[QWidget, QVBoxLayout, CountingLabel, CountingLabel]:
    """``stack`` with a short page (shown) and a tall one, in a window whose first layout pass
    is done (it also takes every page's size hint, which is kept); the labels' counts at 0."""
    short, short_label = _page("short")
    tall, tall_label = _page(LONG)
    stack.addWidget(short)
    stack.addWidget(tall)
    stack.setCurrentIndex(0)
    outer, layout = _in_window(stack, qtbot)
    layout.totalHeightForWidth(180)
    short_label.asked = tall_label.asked = 0
    return outer, layout, short_label, tall_label


def test_the_stack_asks_only_its_current_page(qtbot):
    stack = PageStack()
    _outer, layout, short_label, tall_label = _short_and_tall(stack, qtbot)
    short_h = layout.totalHeightForWidth(200)
    for width in (210, 220, 230, 240):  # a window being resized
        layout.totalHeightForWidth(width)
    assert tall_label.asked == 0 and short_label.asked >= 5
    stack.setCurrentIndex(1)
    tall_h = layout.totalHeightForWidth(200)
    assert tall_h > 3 * short_h  # the tall page's answer now, not the one cached for the short page


def test_qt_s_own_stack_asks_every_page(qtbot):
    """The behaviour PageStack replaces (if Qt changes it, PageStack is no longer needed)."""
    _outer, layout, _short_label, tall_label = _short_and_tall(QStackedWidget(), qtbot)
    for width in (200, 210, 220, 230, 240):
        layout.totalHeightForWidth(width)
    assert tall_label.asked >= 5


def test_the_minimum_size_is_every_page_s(qtbot):
    stack = PageStack()
    narrow, _ = _page("short")
    wide = QWidget()
    wide.setMinimumWidth(600)
    stack.addWidget(narrow)
    stack.addWidget(wide)
    stack.setCurrentIndex(0)
    qtbot.addWidget(stack)
    assert stack.minimumSizeHint().width() >= 600  # the window does not shrink on a step change
