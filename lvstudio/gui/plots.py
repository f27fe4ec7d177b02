"""Live plots of a run against its step: volume (with the target's), quality, fit error.

Each plot is a small ``QPainter`` widget (axes, ticks, a polyline per curve, a legend) rather
than a QtCharts view: on a software rasteriser a QtCharts scene update cost ~10 ms per chart,
which during a run was most of an event-loop pass; these draw in about a millisecond and only
on the next frame. The plots draw the rows of :attr:`lvstudio.gui.state.RunModel.history`.
"""

from __future__ import annotations

import math

import numpy as np
from PySide6 import QtCore, QtGui, QtWidgets

#: (title, [(history key, legend, colour, dashed)]) per chart.
CHARTS = (
    (
        "Volume",
        [("volume", "mesh", "#f0a43a", False), ("target_volume", "target", "#e8e2d6", True)],
    ),
    (
        "Cell quality",
        [("min_quality", "min", "#e0452f", False), ("mean_quality", "mean", "#55b96b", False)],
    ),
    (
        "Fit error",
        [("fit_mean", "mean", "#4aa3df", False), ("fit_max", "max", "#b48ead", False)],
    ),
)
BACKGROUND = "#232833"
GRID = "#3a4150"
TEXT = "#c8ccd2"


def nice_ticks(lo: float, hi: float, n: int = 5) -> np.ndarray:
    """About ``n`` round tick values covering ``[lo, hi]`` (1, 2, 5 times a power of ten)."""
    span = hi - lo
    if not math.isfinite(span) or span <= 0:
        return np.array([lo])
    raw = span / max(n - 1, 1)
    mag = 10.0 ** math.floor(math.log10(raw))
    step = next(m * mag for m in (1, 2, 5, 10) if m * mag >= raw)
    first = math.ceil(lo / step - 1e-9) * step
    return np.arange(first, hi + 0.5 * step, step)


class LivePlot(QtWidgets.QWidget):
    """One plot of a few curves sharing a step axis; points are appended as a run goes."""

    MARGINS = (52, 24, 12, 38)  # left, top, right, bottom (pixels)

    def __init__(self, title: str, curves, parent=None):
        super().__init__(parent)
        self.title = title
        self.curves = [
            (key, legend, QtGui.QColor(colour), dashed) for key, legend, colour, dashed in curves
        ]
        self.data: dict[str, list[tuple[float, float]]] = {key: [] for key, *_ in curves}
        self.setMinimumSize(180, 140)
        self.setSizePolicy(
            QtWidgets.QSizePolicy.Policy.Expanding, QtWidgets.QSizePolicy.Policy.Expanding
        )

    def clear(self) -> None:
        for pts in self.data.values():
            pts.clear()
        self.update()

    def add_points(self, rows: list[dict[str, float]]) -> None:
        """Append one point per row to every curve whose key the row has (finite values)."""
        for key, pts in self.data.items():
            pts.extend((float(r["step"]), float(r[key])) for r in rows if _finite(r.get(key)))
        self.update()

    def set_line(self, key: str, value: float | None, steps: float) -> None:
        """A horizontal reference line (e.g. the target volume) across the step axis."""
        self.data[key] = (
            []
            if value is None or not _finite(value)
            else [(0.0, float(value)), (max(float(steps), 1.0), float(value))]
        )
        self.update()

    # -- drawing ---------------------------------------------------------------------------

    def ranges(self) -> tuple[float, float, float, float]:
        """``(x0, x1, y0, y1)`` the axes show: steps from 0 in tens, values padded by 6 %."""
        xs = [x for pts in self.data.values() for x, _ in pts]
        ys = [y for pts in self.data.values() for _, y in pts]
        x1 = max(10.0, math.ceil(max(xs, default=0.0) / 10.0) * 10.0)
        if not ys:
            return 0.0, x1, 0.0, 1.0
        lo, hi = min(ys), max(ys)
        pad = 0.06 * (hi - lo) or 0.05 * abs(hi) or 0.05
        return 0.0, x1, lo - pad, hi + pad

    def paintEvent(self, event: QtGui.QPaintEvent) -> None:  # noqa: N802 (Qt's name)
        p = QtGui.QPainter(self)
        p.fillRect(self.rect(), QtGui.QColor(BACKGROUND))
        left, top, right, bottom = self.MARGINS
        area = QtCore.QRectF(left, top, self.width() - left - right, self.height() - top - bottom)
        if area.width() < 10 or area.height() < 10:
            return
        x0, x1, y0, y1 = self.ranges()

        def to_px(x: float, y: float) -> QtCore.QPointF:
            return QtCore.QPointF(
                area.left() + (x - x0) / (x1 - x0) * area.width(),
                area.bottom() - (y - y0) / (y1 - y0) * area.height(),
            )

        font = p.font()
        font.setPointSizeF(8.0)
        p.setFont(font)
        fm = QtGui.QFontMetrics(font)
        p.setPen(QtGui.QPen(QtGui.QColor(GRID), 1))
        for x in nice_ticks(x0, x1, 6):
            a = to_px(x, y0)
            p.drawLine(a, QtCore.QPointF(a.x(), area.top()))
        for y in nice_ticks(y0, y1, 5):
            a = to_px(x0, y)
            p.drawLine(a, QtCore.QPointF(area.right(), a.y()))
        p.setPen(QtGui.QColor(TEXT))
        for x in nice_ticks(x0, x1, 6):
            a = to_px(x, y0)
            text = f"{x:g}"
            p.drawText(
                QtCore.QPointF(
                    a.x() - fm.horizontalAdvance(text) / 2, area.bottom() + fm.ascent() + 2
                ),
                text,
            )
        for y in nice_ticks(y0, y1, 5):
            a = to_px(x0, y)
            text = f"{y:.3g}"
            p.drawText(
                QtCore.QPointF(
                    area.left() - fm.horizontalAdvance(text) - 4, a.y() + fm.ascent() / 2 - 1
                ),
                text,
            )
        title = QtGui.QFont(font)
        title.setBold(True)
        title.setPointSizeF(9.0)
        p.setFont(title)
        p.drawText(
            QtCore.QRectF(0, 2, self.width(), top - 4),
            QtCore.Qt.AlignmentFlag.AlignCenter,
            self.title,
        )
        p.setFont(font)
        p.setRenderHint(QtGui.QPainter.RenderHint.Antialiasing)
        p.setClipRect(area)
        for key, _, colour, dashed in self.curves:
            pts = self.data[key]
            if not pts:
                continue
            pen = QtGui.QPen(colour, 2.0)
            if dashed:
                pen.setStyle(QtCore.Qt.PenStyle.DashLine)
            p.setPen(pen)
            p.drawPolyline(QtGui.QPolygonF([to_px(x, y) for x, y in pts]))
        p.setClipping(False)
        # Legend under the step axis: "step" on the left, the curves on the right.
        base = self.height() - 6
        p.setPen(QtGui.QColor(TEXT))
        p.drawText(QtCore.QPointF(area.left(), base), "step")
        x = area.right()
        for _key, legend, colour, _ in reversed(self.curves):
            w = fm.horizontalAdvance(legend)
            x -= w
            p.setPen(QtGui.QColor(TEXT))
            p.drawText(QtCore.QPointF(x, base), legend)
            x -= 14
            p.fillRect(QtCore.QRectF(x, base - 7, 10, 6), colour)
            x -= 10
        p.end()


def _finite(v) -> bool:
    return v is not None and math.isfinite(v)


class RunPlots(QtWidgets.QWidget):
    """The three live plots (side by side, or stacked if ``vertical``), fed from a history."""

    def __init__(self, vertical: bool = False, parent=None):
        super().__init__(parent)
        layout = QtWidgets.QVBoxLayout(self) if vertical else QtWidgets.QHBoxLayout(self)
        layout.setContentsMargins(0, 0, 0, 0)
        self.charts = {title: LivePlot(title, curves, self) for title, curves in CHARTS}
        for chart in self.charts.values():
            layout.addWidget(chart)
        self._shown = 0
        self._target: float | None = None

    @property
    def volume(self) -> LivePlot:
        return self.charts["Volume"]

    def clear(self) -> None:
        for c in self.charts.values():
            c.clear()
        self._shown = 0
        self._target = None

    def update_from(self, history: list[dict[str, float]], target_volume: float | None) -> None:
        """Draw the rows not drawn yet (a run's history only grows)."""
        if len(history) < self._shown:
            self.clear()
        new = history[self._shown :]
        self._shown = len(history)
        for c in self.charts.values():
            c.add_points(new)
        if target_volume is not None:
            self._target = target_volume
        last = history[-1]["step"] if history else 1.0
        self.volume.set_line("target_volume", self._target, max(10.0, math.ceil(last / 10) * 10))

    def set_history(self, history: list[dict[str, float]], target_volume: float | None) -> None:
        """Redraw every curve from ``history`` (a finished run's complete one)."""
        self.clear()
        self.update_from(history, target_volume)

    def points(self, chart: str, key: str) -> list[tuple[float, float]]:
        """The (step, value) points of one curve (what the tests read)."""
        return list(self.charts[chart].data[key])
