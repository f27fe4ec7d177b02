"""The parameter dock, built from the engine's field metadata (``params.field_specs()``).

One group per stage, one row per parameter: its name and unit, an editor that cannot hold an
invalid value (spin boxes bounded by the field's range, combo boxes for choices, check boxes
for switches), the one-line help under it and as tooltip, and a mark where the value differs
from the default. Presets: the shipped ones in a combo box, Load/Save TOML, Reset.
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

from PySide6 import QtCore, QtGui, QtWidgets

from lvstudio.engine import templates
from lvstudio.engine.assets import presets
from lvstudio.engine.atomic import write_text
from lvstudio.engine.errors import LVStudioError
from lvstudio.engine.params import FitParams, field_specs

from .state import Parameters

#: Group titles, in the pipeline's order (top-level parameters under "General").
STAGE_TITLES = {
    "": "General",
    "placement": "Placement",
    "distance": "Distance g",
    "edge": "Edge map f",
    "gvf": "Gradient vector flow",
    "flow": "Deformation",
    "snap": "Snap and relax",
    "smooth": "Smoothing",
}
UNIT_WORDS = {"L": "× L (target size)", "h": "× h", "sigma": "× σ", "L^2": "× L²"}


class SciSpinBox(QtWidgets.QDoubleSpinBox):
    """A bounded float spin box that shows and accepts scientific notation (``1e-4``)."""

    def __init__(self, lo: float, hi: float, parent=None):
        super().__init__(parent)
        self.setDecimals(12)
        self.setRange(lo, hi)
        self.setStepType(QtWidgets.QAbstractSpinBox.StepType.AdaptiveDecimalStepType)
        self.setKeyboardTracking(False)
        self.setAccelerated(True)

    def textFromValue(self, value: float) -> str:  # noqa: N802 (Qt's name)
        return f"{value:.6g}"

    def valueFromText(self, text: str) -> float:  # noqa: N802
        try:
            return float(text)
        except ValueError:
            return self.value()

    def validate(self, text: str, pos: int):
        s = text.strip()
        state = QtGui.QValidator.State
        try:
            v = float(s)
        except ValueError:
            partial = s in ("", "-", "+", ".") or s.lower().endswith(("e", "e-", "e+"))
            return (state.Intermediate if partial else state.Invalid), text, pos
        if not math.isfinite(v):
            return state.Invalid, text, pos
        ok = self.minimum() <= v <= self.maximum()
        return (state.Acceptable if ok else state.Intermediate), text, pos


def _stage_of(key: str) -> str:
    return key.split(".")[0] if "." in key else ""


def _stage_doc(stage: str) -> str:
    if not stage:
        return "What to fit with, and how."
    cls = next(f.default_factory for f in dataclasses.fields(FitParams) if f.name == stage)
    return (cls.__doc__ or "").strip().splitlines()[0]


class ParameterPanel(QtWidgets.QWidget):
    """Edits a :class:`~lvstudio.gui.state.Parameters`; errors go to :attr:`error`."""

    error = QtCore.Signal(str)
    saved = QtCore.Signal(str)

    def __init__(self, parameters: Parameters, parent=None):
        super().__init__(parent)
        self.parameters = parameters
        self.editors: dict[str, QtWidgets.QWidget] = {}
        self.labels: dict[str, QtWidgets.QLabel] = {}
        outer = QtWidgets.QVBoxLayout(self)
        outer.setContentsMargins(4, 4, 4, 4)
        bar = QtWidgets.QHBoxLayout()
        bar.addWidget(QtWidgets.QLabel("Preset"))
        self.preset_box = QtWidgets.QComboBox()
        self.preset_box.setObjectName("preset")
        self.preset_box.addItem("defaults", None)
        for name, path in presets().items():
            self.preset_box.addItem(name, str(path))
        self.preset_box.setToolTip("Shipped presets (assets/presets); Load… reads any TOML file")
        self.preset_box.activated.connect(self._preset_chosen)
        bar.addWidget(self.preset_box, 1)
        self.load_button = QtWidgets.QToolButton(text="Load…")
        self.save_button = QtWidgets.QToolButton(text="Save…")
        self.reset_button = QtWidgets.QToolButton(text="Reset")
        self.reset_button.setToolTip("Every parameter back to its default")
        for b in (self.load_button, self.save_button, self.reset_button):
            bar.addWidget(b)
        outer.addLayout(bar)
        self.source = QtWidgets.QLabel()
        self.source.setStyleSheet("color: #9aa3ad;")
        outer.addWidget(self.source)

        scroll = QtWidgets.QScrollArea()
        scroll.setWidgetResizable(True)
        scroll.setFrameShape(QtWidgets.QFrame.Shape.NoFrame)
        body = QtWidgets.QWidget()
        self._body = QtWidgets.QVBoxLayout(body)
        self._body.setContentsMargins(0, 0, 0, 0)
        scroll.setWidget(body)
        outer.addWidget(scroll, 1)
        self._build()
        self._body.addStretch(1)

        self.load_button.clicked.connect(self._load_dialog)
        self.save_button.clicked.connect(self._save_dialog)
        self.reset_button.clicked.connect(self.parameters.reset)
        self.parameters.changed.connect(self._changed)
        self._changed(None)

    # -- building ---------------------------------------------------------------------------

    def _build(self) -> None:
        groups: dict[str, QtWidgets.QFormLayout] = {}
        defaults = FitParams().flat()
        for key, spec in field_specs().items():
            stage = _stage_of(key)
            if stage not in groups:
                box = QtWidgets.QGroupBox(STAGE_TITLES.get(stage, stage))
                box.setObjectName(f"group_{stage or 'general'}")
                form = QtWidgets.QFormLayout(box)
                form.setFieldGrowthPolicy(
                    QtWidgets.QFormLayout.FieldGrowthPolicy.AllNonFixedFieldsGrow
                )
                doc = QtWidgets.QLabel(_stage_doc(stage))
                doc.setWordWrap(True)
                doc.setStyleSheet("color: #9aa3ad; font-style: italic;")
                form.addRow(doc)
                groups[stage] = form
                self._body.addWidget(box)
            meta = spec.metadata
            editor = self._editor(key, spec.default, meta)
            unit = meta.get("unit") or ""
            name = key.split(".")[-1].replace("_", " ")
            label = QtWidgets.QLabel(name + (f" [{unit}]" if unit else ""))
            tip = self._tooltip(meta, defaults[key])
            for w in (label, editor):
                w.setToolTip(tip)
            help_label = QtWidgets.QLabel(meta.get("help", ""))
            help_label.setWordWrap(True)
            help_label.setStyleSheet("color: #8b949e; font-size: 9pt;")
            cell = QtWidgets.QWidget()
            v = QtWidgets.QVBoxLayout(cell)
            v.setContentsMargins(0, 0, 0, 2)
            v.setSpacing(1)
            v.addWidget(editor)
            v.addWidget(help_label)
            groups[stage].addRow(label, cell)
            self.editors[key] = editor
            self.labels[key] = label

    @staticmethod
    def _tooltip(meta: dict, default) -> str:
        parts = [meta.get("help", "")]
        unit = meta.get("unit")
        if unit:
            parts.append(f"unit: {UNIT_WORDS.get(unit, unit)}")
        if meta.get("choices"):
            parts.append("one of: " + ", ".join(meta["choices"]))
        elif meta.get("min") is not None or meta.get("max") is not None:
            parts.append(f"range: [{meta.get('min')}, {meta.get('max')}]")
        parts.append(f"default: {default}")
        return "\n".join(p for p in parts if p)

    def _editor(self, key: str, default, meta: dict) -> QtWidgets.QWidget:
        if meta.get("choices"):
            w = QtWidgets.QComboBox()
            w.addItems(list(meta["choices"]))
            w.currentTextChanged.connect(lambda v, k=key: self._set(k, v))
        elif isinstance(default, bool):
            w = QtWidgets.QCheckBox()
            w.toggled.connect(lambda v, k=key: self._set(k, bool(v)))
        elif isinstance(default, int):
            w = QtWidgets.QSpinBox()
            w.setRange(int(meta.get("min") or 0), int(min(meta.get("max") or 2**31 - 1, 2**31 - 1)))
            w.setKeyboardTracking(False)
            w.valueChanged.connect(lambda v, k=key: self._set(k, int(v)))
        elif isinstance(default, float):
            lo = meta.get("min")
            hi = meta.get("max")
            w = SciSpinBox(-1e300 if lo is None else lo, 1e300 if hi is None else hi)
            w.valueChanged.connect(lambda v, k=key: self._set(k, float(v)))
        elif key == "template":
            w = QtWidgets.QComboBox()
            w.setEditable(True)
            auto = list(templates.AUTO)
            names = list(dict.fromkeys([*auto, *templates.ALIASES, *templates.template_names()]))
            w.addItems([n for n in names if n != "refined"])
            w.lineEdit().editingFinished.connect(lambda k=key, b=w: self._set(k, b.currentText()))
            w.activated.connect(lambda _i, k=key, b=w: self._set(k, b.currentText()))
        else:
            w = QtWidgets.QLineEdit()
            w.editingFinished.connect(lambda k=key, e=w: self._set(k, e.text()))
        w.setObjectName(f"param_{key}")
        return w

    # -- model <-> editors ------------------------------------------------------------------

    def _set(self, key: str, value) -> None:
        if self._refreshing:
            return
        try:
            self.parameters.set(key, value)
        except LVStudioError as err:
            self.error.emit(str(err))
            self._changed(key)

    _refreshing = False

    def _changed(self, key: str | None) -> None:
        keys = list(self.editors) if key is None else [key]
        flat = self.parameters.params.flat()
        self._refreshing = True
        try:
            for k in keys:
                self._show(self.editors[k], flat[k])
                changed = self.parameters.differs_from_default(k)
                font = self.labels[k].font()
                font.setBold(changed)
                self.labels[k].setFont(font)
        finally:
            self._refreshing = False
        self.source.setText(
            f"from: {self.parameters.source}" + (" (edited)" if key is not None else "")
        )

    @staticmethod
    def _show(w: QtWidgets.QWidget, value) -> None:
        if isinstance(w, QtWidgets.QComboBox):
            if w.isEditable():
                w.setCurrentText(str(value))
            else:
                w.setCurrentIndex(w.findText(str(value)))
        elif isinstance(w, QtWidgets.QCheckBox):
            w.setChecked(bool(value))
        elif isinstance(w, QtWidgets.QAbstractSpinBox):
            w.setValue(value)
        elif isinstance(w, QtWidgets.QLineEdit):
            w.setText(str(value))

    # -- presets ----------------------------------------------------------------------------

    def _preset_chosen(self, index: int) -> None:
        path = self.preset_box.itemData(index)
        if path is None:
            self.parameters.reset()
            return
        self.load(path)

    def load(self, path: str | Path) -> None:
        try:
            self.parameters.load(path)
        except LVStudioError as err:
            self.error.emit(str(err))

    def save(self, path: str | Path) -> None:
        try:
            write_text(path, self.parameters.toml(f"saved from LV Studio ({Path(path).name})"))
        except LVStudioError as err:
            self.error.emit(str(err))
            return
        self.saved.emit(str(path))

    def _load_dialog(self) -> None:
        path, _ = QtWidgets.QFileDialog.getOpenFileName(
            self, "Load parameters", "", "TOML presets (*.toml);;All files (*)"
        )
        if path:
            self.load(path)

    def _save_dialog(self) -> None:
        path, _ = QtWidgets.QFileDialog.getSaveFileName(
            self, "Save parameters", "preset.toml", "TOML presets (*.toml)"
        )
        if path:
            self.save(path)
