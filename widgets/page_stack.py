"""A stack of pages whose height for a given width is its current page's alone.

``QStackedLayout`` answers height-for-width with the largest answer of *every* page, asking
each page directly; the studio's seven step pages are full of word-wrapped labels, so each
layout pass of the window shaped the text of all seven (a native profile of the window's first
second: a third of the GUI thread's time in ``QStackedLayout::heightForWidth``). Only the page
on show is laid out in the stack's rectangle, so only its answer matters. Size hints and
minimum sizes stay those of all pages: the window keeps one minimum size whichever step shows
(it must not grow or shrink by itself on a step change).

A ``QStackedWidget`` cannot be given this: layouts above a widget ask its layout, not the
widget, so the answer is overridden in the layout (``CurrentPageLayout``).
"""

from __future__ import annotations

from PySide6.QtWidgets import QStackedLayout, QWidget


class CurrentPageLayout(QStackedLayout):
    def hasHeightForWidth(self) -> bool:
        page = self.currentWidget()
        return page is not None and page.hasHeightForWidth()

    def heightForWidth(self, width: int) -> int:
        page = self.currentWidget()
        if page is None:
            return -1
        layout = page.layout()  # as QWidgetItem asks a widget with a layout
        return layout.totalHeightForWidth(width) if layout is not None else page.heightForWidth(width)


class PageStack(QWidget):
    """The parts of ``QStackedWidget``'s interface the studio uses."""

    def __init__(self, parent: QWidget | None = None) -> None:
        super().__init__(parent)
        self._pages = CurrentPageLayout(self)
        self._pages.setContentsMargins(0, 0, 0, 0)
        # another page's height for the width: the layouts above must ask again
        self._pages.currentChanged.connect(lambda _index: self._pages.invalidate())

    def addWidget(self, page: QWidget) -> int:
        return self._pages.addWidget(page)

    def currentIndex(self) -> int:
        return self._pages.currentIndex()

    def setCurrentIndex(self, index: int) -> None:
        self._pages.setCurrentIndex(index)
