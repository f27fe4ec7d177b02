"""A progress bar that repaints with the next frame instead of at once.

``QProgressBar.setValue`` repaints synchronously; in a window that holds OpenGL views every
repaint recomposes the whole window (tens of ms with a software rasteriser). This bar only
schedules an update, so a run's progress costs nothing between two frames.
"""

from __future__ import annotations

from PySide6 import QtCore, QtGui, QtWidgets


class ProgressBar(QtWidgets.QWidget):
    """Percent done (0-100) as a filled bar with its number, painted on the next frame."""

    def __init__(self, parent=None):
        super().__init__(parent)
        self._value = 0
        self.setMinimumHeight(18)
        self.setSizePolicy(QtWidgets.QSizePolicy.Policy.Fixed, QtWidgets.QSizePolicy.Policy.Fixed)

    def value(self) -> int:
        return self._value

    def setValue(self, value: int) -> None:  # noqa: N802 (QProgressBar's name)
        value = max(0, min(100, int(value)))
        if value != self._value:
            self._value = value
            self.update()

    def sizeHint(self) -> QtCore.QSize:  # noqa: N802
        return QtCore.QSize(220, 18)

    def paintEvent(self, event: QtGui.QPaintEvent) -> None:  # noqa: N802
        p = QtGui.QPainter(self)
        pal = self.palette()
        r = self.rect().adjusted(1, 2, -1, -2)
        p.setPen(pal.color(QtGui.QPalette.ColorRole.Mid))
        p.setBrush(pal.color(QtGui.QPalette.ColorRole.Base))
        p.drawRoundedRect(r, 3, 3)
        if self._value:
            done = QtCore.QRect(r.x(), r.y(), round(r.width() * self._value / 100), r.height())
            p.setPen(QtCore.Qt.PenStyle.NoPen)
            p.setBrush(pal.color(QtGui.QPalette.ColorRole.Highlight))
            p.drawRoundedRect(done, 3, 3)
        p.setPen(pal.color(QtGui.QPalette.ColorRole.Text))
        p.drawText(r, QtCore.Qt.AlignmentFlag.AlignCenter, f"{self._value}%")
