"""The sweep dock: a grid of parameter values to try, and a sortable table of the results.

The grid is what ``lvstudio sweep --set key=a,b,c`` takes (parsed and ranked by
:mod:`lvstudio.workers.sweep`); the table has that command's columns, one row per point,
filled in as the points finish. Clicking a row shows that point's mesh.
"""

from __future__ import annotations

import math
import re
from typing import Any

import numpy as np
from PySide6 import QtCore, QtGui, QtWidgets

from lvstudio.engine.errors import LVStudioError
from lvstudio.engine.params import field_specs
from lvstudio.workers.sweep import Axis, columns, grid_points, parse_grid

#: What a new axis row proposes.
DEFAULT_AXIS = ("edge.sigma", "0.05, 0.1, 0.2")
_LINSPACE = re.compile(r"^\s*([^:,]+):([^:,]+):(\d+)\s*$")


def sweepable_keys() -> list[str]:
    """Parameters a sweep can vary (all but the template, which is a file or a name)."""
    return [k for k in field_specs() if k != "template"]


def expand_values(text: str) -> str:
    """``"0.05:0.2:4"`` (start:stop:count) -> ``"0.05,0.1,0.15,0.2"``; other text unchanged."""
    m = _LINSPACE.match(text)
    if m is None:
        return text
    try:
        values = np.linspace(float(m.group(1)), float(m.group(2)), int(m.group(3)))
    except ValueError:
        return text
    return ",".join(f"{v:.6g}" for v in values)


def grid_of(items: list[str]) -> tuple[list[Axis], list[dict[str, Any]]]:
    """The varied axes of ``--set``-style items and every point of their grid."""
    axes, _ = parse_grid(items)
    if not axes:
        raise LVStudioError("sweep: give at least one parameter two or more values")
    return axes, grid_points(axes)


def point_names(n: int) -> list[str]:
    """The names :func:`lvstudio.workers.sweep.run_sweep` gives its points."""
    width = max(3, len(str(n - 1)))
    return [f"p{i:0{width}d}" for i in range(n)]


def _format(value, fmt: str) -> str:
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return ""
    if fmt and isinstance(value, int | float) and not isinstance(value, bool):
        try:
            return format(value, fmt)
        except ValueError:
            return str(value)
    return str(value)


class SweepPanel(QtWidgets.QWidget):
    """Axes (parameter + values) above a results table; emits what the window should do."""

    run_requested = QtCore.Signal(list)  # ["key=a,b,c", ...]
    row_chosen = QtCore.Signal(str)  # point name
    use_requested = QtCore.Signal(str)
    error = QtCore.Signal(str)

    def __init__(self, parent=None):
        super().__init__(parent)
        layout = QtWidgets.QVBoxLayout(self)
        self.axes = QtWidgets.QTableWidget(0, 2)
        self.axes.setObjectName("sweep_axes")
        self.axes.setHorizontalHeaderLabels(["parameter", "values: a, b, c  or  start:stop:n"])
        self.axes.horizontalHeader().setStretchLastSection(True)
        self.axes.verticalHeader().setVisible(False)
        self.axes.setMaximumHeight(130)
        layout.addWidget(self.axes)
        row = QtWidgets.QHBoxLayout()
        self.add_button = QtWidgets.QToolButton(text="+ axis")
        self.remove_button = QtWidgets.QToolButton(text="− axis")
        self.count = QtWidgets.QLabel()
        self.count.setWordWrap(True)
        self.run_button = QtWidgets.QPushButton("Run sweep")
        self.run_button.setObjectName("run_sweep")
        for w in (self.add_button, self.remove_button):
            row.addWidget(w)
        row.addWidget(self.count, 1)
        row.addWidget(self.run_button)
        layout.addLayout(row)

        self.model = QtGui.QStandardItemModel(0, 0, self)
        self.proxy = QtCore.QSortFilterProxyModel(self)
        self.proxy.setSourceModel(self.model)
        self.proxy.setSortRole(QtCore.Qt.ItemDataRole.UserRole)
        self.table = QtWidgets.QTableView()
        self.table.setObjectName("sweep_results")
        self.table.setModel(self.proxy)
        self.table.setSortingEnabled(True)
        self.table.setSelectionBehavior(QtWidgets.QAbstractItemView.SelectionBehavior.SelectRows)
        self.table.setSelectionMode(QtWidgets.QAbstractItemView.SelectionMode.SingleSelection)
        self.table.setEditTriggers(QtWidgets.QAbstractItemView.EditTrigger.NoEditTriggers)
        self.table.verticalHeader().setVisible(False)
        self.table.setAlternatingRowColors(True)
        self.table.setToolTip("Click a row to show its mesh; click a header to sort")
        layout.addWidget(self.table, 1)
        self.use_button = QtWidgets.QPushButton("Use these parameters")
        self.use_button.setEnabled(False)
        layout.addWidget(self.use_button)

        self.axes.itemChanged.connect(self._recount)
        self.add_button.clicked.connect(lambda: self.add_axis(*DEFAULT_AXIS))
        self.remove_button.clicked.connect(self._remove_axis)
        self.run_button.clicked.connect(self.request_run)
        self.table.clicked.connect(self._clicked)
        self.use_button.clicked.connect(self._use)
        self.columns: list[tuple[str, str, str]] = []
        self.names: list[str] = []
        self.add_axis(*DEFAULT_AXIS)

    # -- axes -------------------------------------------------------------------------------

    def add_axis(self, key: str, values: str) -> None:
        r = self.axes.rowCount()
        self.axes.insertRow(r)
        box = QtWidgets.QComboBox()
        box.addItems(sweepable_keys())
        box.setCurrentText(key)
        box.currentTextChanged.connect(self._recount)
        self.axes.setCellWidget(r, 0, box)
        self.axes.setItem(r, 1, QtWidgets.QTableWidgetItem(values))
        self._recount()

    def _remove_axis(self) -> None:
        if self.axes.rowCount():
            r = self.axes.currentRow()
            self.axes.removeRow(r if r >= 0 else self.axes.rowCount() - 1)
        self._recount()

    def items(self) -> list[str]:
        """The grid as ``lvstudio sweep --set`` items, ``["edge.sigma=0.05,0.1", ...]``."""
        out = []
        for r in range(self.axes.rowCount()):
            item = self.axes.item(r, 1)
            values = expand_values(item.text() if item else "").replace(" ", "")
            out.append(f"{self.axes.cellWidget(r, 0).currentText()}={values}")
        return out

    def grid(self) -> tuple[list[Axis], list[dict[str, Any]]]:
        """The axes and every point (raises ``LVStudioError`` naming the bad key or value)."""
        return grid_of(self.items())

    def _recount(self, *_):
        try:
            n = len(self.grid()[1])
            self.count.setText(f"{n} fits")
            self.count.setStyleSheet("")
        except LVStudioError as err:
            self.count.setText(str(err))
            self.count.setStyleSheet("color: #ff6b57;")

    def request_run(self) -> None:
        try:
            self.grid()
        except LVStudioError as err:
            self.error.emit(str(err))
            return
        self.run_requested.emit(self.items())

    # -- results ----------------------------------------------------------------------------

    def start(self, axes: list[Axis], points: list[dict[str, Any]]) -> None:
        """Empty the table for a new sweep: one row per point, status 'queued'."""
        self.columns = columns(axes)
        self.names = point_names(len(points))
        self.model.clear()
        self.model.setHorizontalHeaderLabels([h for h, _, _ in self.columns])
        for name, point in zip(self.names, points, strict=True):
            row = {"point": name, "status": "queued", **point}
            self.model.appendRow([self._item(row.get(k), f, name) for _, k, f in self.columns])
        self.table.resizeColumnsToContents()
        self.use_button.setEnabled(False)

    def update_row(self, row: dict) -> None:
        """Fill the row of a settled point (a row of :func:`run_sweep`'s ``on_row``)."""
        name = row.get("point", row.get("frame"))
        if name not in self.names:
            return
        r = self.names.index(name)
        for c, (_, key, fmt) in enumerate(self.columns):
            if key in row:
                self.model.setItem(r, c, self._item(row[key], fmt, name))
        self.table.resizeColumnsToContents()

    def finish(self, ranked: list[dict]) -> None:
        for row in ranked:
            self.update_row(row)
        self.table.sortByColumn(0, QtCore.Qt.SortOrder.AscendingOrder)

    @staticmethod
    def _item(value, fmt: str, name: str) -> QtGui.QStandardItem:
        item = QtGui.QStandardItem(_format(value, fmt))
        if isinstance(value, bool) or not isinstance(value, int | float) or value != value:
            sort = str(value) if value is not None else ""
        else:
            sort = float(value)
        item.setData(sort, QtCore.Qt.ItemDataRole.UserRole)
        item.setData(name, QtCore.Qt.ItemDataRole.UserRole + 1)
        return item

    def _name_at(self, proxy_index: QtCore.QModelIndex) -> str:
        return self.proxy.data(proxy_index, QtCore.Qt.ItemDataRole.UserRole + 1)

    def _clicked(self, index: QtCore.QModelIndex) -> None:
        self.use_button.setEnabled(True)
        self.row_chosen.emit(self._name_at(index))

    def _use(self) -> None:
        rows = self.table.selectionModel().selectedRows()
        if rows:
            self.use_requested.emit(self._name_at(rows[0]))

    def click_row(self, view_row: int) -> str:
        """Click the ``view_row``-th row as currently sorted; returns its point name."""
        index = self.proxy.index(view_row, 0)
        self.table.selectRow(view_row)
        self._clicked(index)
        return self._name_at(index)
