"""The report dock (what the selection extracts to, and its caps) and the message log."""

from __future__ import annotations

import time

from PySide6 import QtGui, QtWidgets

from .jobs import SelectionReport

LEVEL_COLOURS = {"info": "#c8ccd2", "warning": "#f0b429", "error": "#ff6b57"}


class ReportPanel(QtWidgets.QWidget):
    """The selection's report as text, and its caps in a table."""

    def __init__(self, parent=None):
        super().__init__(parent)
        layout = QtWidgets.QVBoxLayout(self)
        self.summary = QtWidgets.QLabel("Select faces to see what they extract to.")
        self.summary.setWordWrap(True)
        self.summary.setObjectName("report_summary")
        layout.addWidget(self.summary)
        self.text = QtWidgets.QPlainTextEdit()
        self.text.setReadOnly(True)
        self.text.setObjectName("report_text")
        self.text.setFont(QtGui.QFontDatabase.systemFont(QtGui.QFontDatabase.SystemFont.FixedFont))
        self.text.setLineWrapMode(QtWidgets.QPlainTextEdit.LineWrapMode.NoWrap)
        layout.addWidget(self.text, 1)
        self.caps = QtWidgets.QTableWidget(0, 5)
        self.caps.setObjectName("caps")
        self.caps.setHorizontalHeaderLabels(["tag", "cap", "loop vertices", "perimeter", "area"])
        self.caps.verticalHeader().setVisible(False)
        self.caps.setMaximumHeight(110)
        self.caps.setEditTriggers(QtWidgets.QAbstractItemView.EditTrigger.NoEditTriggers)
        layout.addWidget(self.caps)
        self.current: SelectionReport | None = None

    def clear(self, message: str = "Select faces to see what they extract to.") -> None:
        self.current = None
        self.summary.setText(message)
        self.text.setPlainText("")
        self.caps.setRowCount(0)

    def show_report(self, rep: SelectionReport) -> None:
        self.current = rep
        r = rep.report
        closed = "closed" if r.closed else f"{r.n_boundary_loops} open loops"
        if r.volume is not None:
            vol = f"volume {r.volume:.6g}"
        elif rep.capped is not None:
            vol = f"capped volume {rep.capped.volume:.6g}"
        else:
            vol = "no volume (cannot be capped)"
        warn = "" if r.manifold else "; NOT manifold"
        self.summary.setText(
            f"<b>{r.n_components}</b> component{'s' if r.n_components != 1 else ''}, "
            f"<b>{closed}</b>, {vol}{warn}"
        )
        self.text.setPlainText(rep.text())
        caps = rep.capped.caps if rep.capped is not None else ()
        self.caps.setRowCount(len(caps))
        for i, c in enumerate(caps):
            for j, v in enumerate(
                [c.tag, c.name, len(c.loop), f"{c.perimeter:.4g}", f"{c.area:.4g}"]
            ):
                self.caps.setItem(i, j, QtWidgets.QTableWidgetItem(str(v)))


class LogPanel(QtWidgets.QPlainTextEdit):
    """Timestamped messages of the session: run stages, warnings (amber), errors (red)."""

    def __init__(self, parent=None):
        super().__init__(parent)
        self.setReadOnly(True)
        self.setObjectName("log")
        self.setMaximumBlockCount(5000)
        self.setFont(QtGui.QFontDatabase.systemFont(QtGui.QFontDatabase.SystemFont.FixedFont))
        self.lines: list[tuple[str, str]] = []

    def add(self, level: str, text: str) -> None:
        self.lines.append((level, text))
        stamp = time.strftime("%H:%M:%S")
        colour = LEVEL_COLOURS.get(level, LEVEL_COLOURS["info"])
        safe = text.replace("&", "&amp;").replace("<", "&lt;").replace(">", "&gt;")
        self.appendHtml(f'<span style="color:{colour}">{stamp} {safe}</span>')
