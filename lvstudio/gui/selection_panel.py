"""The selection dock: the face-range field, undo/redo, and the list of the file's parts."""

from __future__ import annotations

import numpy as np
from PySide6 import QtCore, QtGui, QtWidgets

from lvstudio.engine.errors import InputError
from lvstudio.engine.ranges import parse_ranges

from .state import Frame, Selection

INVALID_STYLE = "QLineEdit { border: 2px solid #e0452f; border-radius: 3px; }"
HELP = (
    "Type file-face ranges (0-based, inclusive), click a part, or double-click the heart: "
    "double-click again at the same place to reach the part behind (the LV cavity lies inside "
    "the myocardium). Shift adds, Ctrl removes."
)


class SelectionPanel(QtWidgets.QWidget):
    """Edits a :class:`~lvstudio.gui.state.Selection` of the current frame's faces.

    The range field is validated on every keystroke with the engine's parser: a valid text
    selects at once (one undo step per edit), an invalid one gets a red border and the
    parser's message, and the selection stays as it was.
    """

    zoom_requested = QtCore.Signal()

    def __init__(self, selection: Selection, parent=None):
        super().__init__(parent)
        self.selection = selection
        self.frame: Frame | None = None
        self._typed_faces: np.ndarray | None = None
        layout = QtWidgets.QVBoxLayout(self)
        form = QtWidgets.QHBoxLayout()
        form.addWidget(QtWidgets.QLabel("Faces"))
        self.field = QtWidgets.QLineEdit()
        self.field.setObjectName("face_ranges")
        self.field.setPlaceholderText("e.g. 13036-19553 or 0-3071,11616-11687")
        self.field.setToolTip("File-face ranges, 0-based and inclusive, separated by commas")
        self.field.setClearButtonEnabled(True)
        form.addWidget(self.field, 1)
        layout.addLayout(form)
        self.message = QtWidgets.QLabel(" ")
        self.message.setWordWrap(True)
        self.message.setObjectName("selection_message")
        layout.addWidget(self.message)
        buttons = QtWidgets.QHBoxLayout()
        self.undo_button = QtWidgets.QToolButton(text="Undo")
        self.redo_button = QtWidgets.QToolButton(text="Redo")
        self.clear_button = QtWidgets.QToolButton(text="Clear")
        self.zoom_button = QtWidgets.QToolButton(text="Zoom to selection")
        for b in (self.undo_button, self.redo_button, self.clear_button, self.zoom_button):
            buttons.addWidget(b)
        buttons.addStretch(1)
        layout.addLayout(buttons)
        self.parts = QtWidgets.QTreeWidget()
        self.parts.setObjectName("parts")
        self.parts.setHeaderLabels(["Part", "Faces", "Count", "Closed"])
        self.parts.setRootIsDecorated(False)
        self.parts.setAlternatingRowColors(True)
        self.parts.setSelectionMode(QtWidgets.QAbstractItemView.SelectionMode.ExtendedSelection)
        self.parts.setToolTip("Click a part to select it; Ctrl/Shift-click to combine parts")
        self.parts.header().setSectionResizeMode(0, QtWidgets.QHeaderView.ResizeMode.Stretch)
        layout.addWidget(self.parts, 1)
        hint = QtWidgets.QLabel(HELP)
        hint.setWordWrap(True)
        hint.setStyleSheet("color: #9aa3ad;")
        layout.addWidget(hint)

        self.field.textEdited.connect(self._typed)
        self.field.editingFinished.connect(self.selection.end_edit)
        self.parts.itemClicked.connect(self._part_clicked)
        self.undo_button.clicked.connect(self.selection.undo)
        self.redo_button.clicked.connect(self.selection.redo)
        self.clear_button.clicked.connect(lambda: self.selection.set([]))
        self.zoom_button.clicked.connect(self.zoom_requested)
        self.selection.changed.connect(self._selection_changed)
        self._selection_changed(self.selection.faces)

    # -- frame ------------------------------------------------------------------------------

    def set_frame(self, frame: Frame | None) -> None:
        self.frame = frame
        self.parts.clear()
        if frame is None:
            return
        lv = frame.lv_part()
        for part in frame.parts:
            closed = {True: "yes", False: "no", None: ""}[part.closed]
            item = QtWidgets.QTreeWidgetItem([part.name, part.ranges, str(part.faces.size), closed])
            item.setData(0, QtCore.Qt.ItemDataRole.UserRole, part)
            item.setToolTip(0, f"{part.kind}: {part.name}")
            if part is lv:
                font = item.font(0)
                font.setBold(True)
                for col in range(4):
                    item.setFont(col, font)
                item.setToolTip(0, f"{part.name} (named LV cavity in the file)")
            self.parts.addTopLevelItem(item)
        for col in range(1, 4):
            self.parts.resizeColumnToContents(col)
        self._validate(self.field.text())

    # -- typing -----------------------------------------------------------------------------

    def _typed(self, text: str) -> None:
        faces = self._validate(text)
        if faces is not None:
            self._typed_faces = faces
            self.selection.set(faces, coalesce=True)
            self._typed_faces = None

    def _validate(self, text: str) -> np.ndarray | None:
        """The faces of ``text``, or None after showing why it is invalid."""
        if self.frame is None:
            self._show_error("open a surface first")
            return None
        if not text.strip():
            self._show_ok(0)
            return np.zeros(0, dtype=np.int64)
        try:
            faces = parse_ranges(text, self.frame.n_faces)
        except InputError as err:
            self._show_error(str(err))
            return None
        self._show_ok(faces.size)
        return faces

    def _show_error(self, text: str) -> None:
        self.field.setStyleSheet(INVALID_STYLE)
        self.field.setProperty("valid", False)
        self.message.setStyleSheet("color: #ff6b57;")
        self.message.setText(text)

    def _show_ok(self, n: int) -> None:
        self.field.setStyleSheet("")
        self.field.setProperty("valid", True)
        self.message.setStyleSheet("color: #9aa3ad;")
        total = f" of {self.frame.n_faces}" if self.frame is not None else ""
        self.message.setText(f"{n} faces selected{total}" if n else "nothing selected")

    @property
    def valid(self) -> bool:
        return bool(self.field.property("valid"))

    # -- other ways in ----------------------------------------------------------------------

    def _part_clicked(self, *_):
        faces = [
            it.data(0, QtCore.Qt.ItemDataRole.UserRole).faces for it in self.parts.selectedItems()
        ]
        if faces:
            self.selection.set(np.concatenate(faces))

    def select_part(self, name: str) -> None:
        """Select the part called ``name`` (as if clicked)."""
        for i in range(self.parts.topLevelItemCount()):
            item = self.parts.topLevelItem(i)
            if item.text(0) == name:
                self.parts.setCurrentItem(item)
                self._part_clicked()
                return
        raise KeyError(name)

    def _selection_changed(self, faces: np.ndarray) -> None:
        # While the user types a valid text, keep their spelling; otherwise show the canonical
        # text of whatever changed the selection (a pick, a part, undo).
        typing = self._typed_faces is not None and np.array_equal(self._typed_faces, faces)
        if not typing:
            self.field.setText(self.selection.text)
            self._validate(self.selection.text)
        self._typed_faces = None
        self.undo_button.setEnabled(self.selection.can_undo)
        self.redo_button.setEnabled(self.selection.can_redo)
        for i in range(self.parts.topLevelItemCount()):
            item = self.parts.topLevelItem(i)
            part = item.data(0, QtCore.Qt.ItemDataRole.UserRole)
            inside = bool(faces.size) and bool(np.isin(part.faces, faces).all())
            item.setForeground(1, QtGui.QBrush(QtGui.QColor("#ff7b66" if inside else "#c8ccd2")))
