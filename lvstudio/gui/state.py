"""Qt-free models the views observe: the series, the selection, the parameters, the run.

Each model owns its data and announces changes through :class:`Signal` callbacks (napari's
``EventedModel`` idea without the dependency). Views subscribe and redraw on the Qt thread; the
models never import Qt, so they are tested without a display and a worker could use them too.
"""

from __future__ import annotations

import logging
import re
from collections import OrderedDict
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from lvstudio.engine.errors import InputError
from lvstudio.engine.params import FitParams, load_preset, to_toml
from lvstudio.engine.ranges import format_ranges, parse_ranges
from lvstudio.engine.surface import Surface
from lvstudio.engine.topology import EdgeTable, edge_table, face_components

log = logging.getLogger(__name__)

#: Frames kept in memory by a :class:`Series` (reading one of the samples takes ~0.1 s).
FRAME_CACHE = 8
#: A face-range list inside a header comment, e.g. ``13036-19553`` or ``0-3071, 11616-11687``.
_RANGE_TEXT = re.compile(r"\d+\s*-\s*\d+(?:\s*,\s*\d+(?:\s*-\s*\d+)?)*")


class Signal:
    """A list of callbacks called in connection order with the arguments of :meth:`emit`."""

    def __init__(self):
        self._slots: list[Callable] = []

    def connect(self, slot: Callable) -> None:
        if slot not in self._slots:
            self._slots.append(slot)

    def disconnect(self, slot: Callable) -> None:
        self._slots.remove(slot)

    def emit(self, *args) -> None:
        for slot in list(self._slots):
            slot(*args)


def natural_key(path: str | Path) -> list:
    """Sort key that orders ``heart_t2`` before ``heart_t10`` (numbers compared as numbers)."""
    parts = re.split(r"(\d+)", str(path))
    return [int(p) if p.isdigit() else p.lower() for p in parts]


# -- one frame --------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class Part:
    """A named group of file faces the user can select with one click.

    Attributes
    ----------
    name : what the file calls it (its header comment or label), or ``"component k"``.
    faces : (s,) int64, sorted 0-based file-face indices.
    kind : ``"part"`` (named in the header), ``"label"`` (cell labels) or ``"component"``.
    closed : the faces form a closed surface (known for components), else ``None``.
    """

    name: str
    faces: np.ndarray
    kind: str
    closed: bool | None = None

    @property
    def ranges(self) -> str:
        return format_ranges(self.faces)

    @property
    def looks_like_lv(self) -> bool:
        """The name says left-ventricle cavity (blood pool / endocardium)."""
        low = self.name.lower()
        lv = re.search(r"\blv\b|left ventric", low) is not None
        return lv and any(w in low for w in ("blood", "endo", "cavity", "lumen"))


def header_parts(comments: Iterable[str], n_faces: int) -> list[Part]:
    """Parts named by header comments such as ``part 3: faces 13036-19553 (0-based): LV ...``.

    A line names a part if it holds a valid face-range list for a file of ``n_faces`` faces;
    the name is the text after the first ``:`` that follows the range (or the whole line).
    Lines that say ``1-based`` are read as 1-based.
    """
    out = []
    for line in comments:
        for m in _RANGE_TEXT.finditer(line):
            try:
                faces = parse_ranges(m.group(0), n_faces, one_based="1-based" in line.lower())
            except InputError:
                continue
            after = line[m.end() :]
            name = after.split(":", 1)[1].strip() if ":" in after else ""
            out.append(Part(name or line.strip(), faces, "part"))
            break
    return out


@dataclass(frozen=True, eq=False)
class Frame:
    """One loaded surface file and what the selection tools need to know about it.

    Attributes
    ----------
    path : the file.
    surface : as read (file units).
    parts : named parts, labels and face-connected components, for the parts list.
    component : (k,) int64, the face-connected component of every triangle (for picking).
    """

    path: Path
    surface: Surface
    parts: tuple[Part, ...]
    component: np.ndarray

    @property
    def n_faces(self) -> int:
        """Faces of the file (what face ranges count)."""
        return self.surface.n_source_faces

    def component_faces(self, triangle: int) -> np.ndarray:
        """(s,) int64: the file faces of the component that triangle ``triangle`` belongs to."""
        return np.unique(self.surface.face_source[self.component == self.component[triangle]])

    def lv_part(self) -> Part | None:
        """The part whose name says LV cavity, if exactly one does."""
        hits = [p for p in self.parts if p.looks_like_lv]
        return hits[0] if len(hits) == 1 else None


def frame_parts(
    surface: Surface, comments: Sequence[str], component: np.ndarray, table: EdgeTable
) -> list[Part]:
    """Header parts, then labels, then components not already listed as a part."""
    src = surface.face_source
    n = surface.n_source_faces
    parts = header_parts(comments, n)
    if surface.labels is not None:
        for value in np.unique(surface.labels).tolist():
            faces = np.unique(src[surface.labels == value])
            parts.append(Part(f"label {value}", faces, "label"))
    known = {p.ranges for p in parts}
    order = np.argsort(component, kind="stable")
    splits = np.cumsum(np.bincount(component))[:-1]
    closed = _closed_components(table, component)
    for c, members in enumerate(np.split(order, splits)):
        faces = np.unique(src[members])
        text = format_ranges(faces)
        if text in known:
            parts = [
                Part(p.name, p.faces, p.kind, bool(closed[c])) if p.ranges == text else p
                for p in parts
            ]
            continue
        parts.append(Part(f"component {c}", faces, "component", bool(closed[c])))
    return parts


def _closed_components(table: EdgeTable, component: np.ndarray) -> np.ndarray:
    """(n_components,) bool: no edge of the component has a single face."""
    closed = np.ones(int(component.max()) + 1 if component.size else 0, dtype=bool)
    closed[component[table.boundary // 3]] = False
    return closed


def load_frame(path: str | Path) -> Frame:
    """Read a surface file for display and selection (raises the reader's ``InputError``)."""
    from lvstudio.cli.info import off_header_comments
    from lvstudio.engine.surface_io import read_surface

    path = Path(path)
    surface = read_surface(path)
    comments = off_header_comments(path) if path.suffix.lower() == ".off" else []
    table = edge_table(surface.faces)
    _, component = face_components(surface.faces, table)
    parts = frame_parts(surface, comments, component, table)
    return Frame(path, surface, tuple(parts), component)


# -- the series -------------------------------------------------------------------------------


class Series:
    """The files opened together (one patient's frames), in natural order, one of them current.

    Frames are read on demand and the last :data:`FRAME_CACHE` are kept.

    Signals
    -------
    opened(paths) : a new series replaced the old one.
    frame_changed(index, frame) : the current frame changed (also after ``opened``).
    """

    def __init__(self, loader: Callable[[Path], Frame] = load_frame):
        self._loader = loader
        self.paths: list[Path] = []
        self.index = -1
        self._cache: OrderedDict[Path, Frame] = OrderedDict()
        self.opened = Signal()
        self.frame_changed = Signal()

    def __len__(self) -> int:
        return len(self.paths)

    @property
    def frame(self) -> Frame | None:
        return self.load(self.index) if self.paths else None

    def load(self, index: int) -> Frame:
        """The frame ``index`` (read now if not cached)."""
        path = self.paths[index]
        if path in self._cache:
            self._cache.move_to_end(path)
            return self._cache[path]
        frame = self._loader(path)
        self._cache[path] = frame
        while len(self._cache) > FRAME_CACHE:
            self._cache.popitem(last=False)
        return frame

    def open(self, paths: Sequence[str | Path]) -> Frame:
        """Replace the series by ``paths`` (sorted naturally) and show the first frame.

        The first frame is read before anything changes, so a bad file leaves the old series
        in place (its ``InputError`` propagates).
        """
        ordered = sorted({Path(p) for p in paths}, key=natural_key)
        if not ordered:
            raise InputError("no file to open")
        first = self._loader(ordered[0])
        self.paths, self.index = ordered, 0
        self._cache = OrderedDict([(ordered[0], first)])
        self.opened.emit(list(ordered))
        self.frame_changed.emit(0, first)
        return first

    def set_index(self, index: int) -> Frame:
        """Make frame ``index`` current (a bad file raises and the current frame stays)."""
        if not 0 <= index < len(self.paths):
            raise IndexError(f"frame {index} of {len(self.paths)}")
        frame = self.load(index)
        if index != self.index:
            self.index = index
            self.frame_changed.emit(index, frame)
        return frame


# -- the selection ----------------------------------------------------------------------------


class Selection:
    """The selected file faces, with undo/redo.

    Every change pushes the previous selection onto the undo stack, except that consecutive
    changes made with ``coalesce=True`` (the keystrokes of one edit of the range field) make a
    single undo step, closed by :meth:`end_edit`.

    Signals
    -------
    changed(faces) : the selection changed; ``faces (s,) int64`` sorted file faces.
    """

    def __init__(self):
        self.faces = np.zeros(0, dtype=np.int64)
        self._undo: list[np.ndarray] = []
        self._redo: list[np.ndarray] = []
        self._editing = False
        self.changed = Signal()

    @property
    def text(self) -> str:
        return format_ranges(self.faces)

    @property
    def can_undo(self) -> bool:
        return bool(self._undo)

    @property
    def can_redo(self) -> bool:
        return bool(self._redo)

    def set(self, faces, *, coalesce: bool = False) -> bool:
        """Select ``faces`` (any order, duplicates ignored); returns whether anything changed."""
        new = np.unique(np.asarray(faces, dtype=np.int64).ravel())
        if np.array_equal(new, self.faces):
            return False
        if not (coalesce and self._editing):
            self._undo.append(self.faces)
            self._redo.clear()
        self._editing = coalesce
        self.faces = new
        self.changed.emit(self.faces)
        return True

    def set_text(self, text: str, n_faces: int, *, coalesce: bool = False) -> bool:
        """Select the faces of a range text (raises the parser's ``InputError``)."""
        return self.set(parse_ranges(text, n_faces) if text.strip() else [], coalesce=coalesce)

    def add(self, faces) -> bool:
        return self.set(np.union1d(self.faces, np.asarray(faces, dtype=np.int64)))

    def remove(self, faces) -> bool:
        return self.set(np.setdiff1d(self.faces, np.asarray(faces, dtype=np.int64)))

    def end_edit(self) -> None:
        """Close the current typing edit: the next change is a new undo step."""
        self._editing = False

    def undo(self) -> bool:
        return self._step(self._undo, self._redo)

    def redo(self) -> bool:
        return self._step(self._redo, self._undo)

    def _step(self, back: list, forth: list) -> bool:
        """Make the last selection of ``back`` the current one, keeping this one in ``forth``."""
        if not back:
            return False
        forth.append(self.faces)
        self.faces = back.pop()
        self._editing = False
        self.changed.emit(self.faces)
        return True

    def valid_for(self, n_faces: int) -> bool:
        return self.faces.size == 0 or int(self.faces[-1]) < n_faces


# -- the parameters ---------------------------------------------------------------------------


class Parameters:
    """The fit parameters being edited, and where they came from.

    Signals
    -------
    changed(key) : one parameter changed (``key`` = ``"stage.name"``), or all (``None``).
    """

    def __init__(self, params: FitParams | None = None):
        self.params = params or FitParams()
        self.source = "defaults"
        self.changed = Signal()

    def get(self, key: str) -> Any:
        return self.params.flat()[key]

    def set(self, key: str, value: Any) -> None:
        """Set one parameter (raises ``ParameterError`` for a value outside its range)."""
        new = self.params.with_overrides({key: value})
        if new != self.params:
            self.params = new
            self.changed.emit(key)

    def replace(self, params: FitParams, source: str) -> None:
        self.params, self.source = params, source
        self.changed.emit(None)

    def load(self, preset: str | Path) -> None:
        """Load a preset file or a shipped preset's name (raises ``ParameterError``)."""
        self.replace(load_preset(preset), str(preset))

    def reset(self) -> None:
        self.replace(FitParams(), "defaults")

    def toml(self, description: str = "") -> str:
        return to_toml(self.params, description)

    def differs_from_default(self, key: str) -> bool:
        return FitParams().flat()[key] != self.get(key)


# -- the run being watched --------------------------------------------------------------------


@dataclass
class MeshState:
    """The template as last drawn: connectivity from ``placement`` (or the ``smooth`` step,
    whose flips change it), points from later steps."""

    points: np.ndarray
    tets: np.ndarray
    facets: np.ndarray
    quality: np.ndarray | None = None


@dataclass
class RunModel:
    """What a fit's worker has streamed so far (one run; :meth:`reset` starts the next).

    The worker's messages are applied in order by :meth:`apply`; views read the fields and
    subscribe to :attr:`changed`, which is emitted once per batch with the set of aspects that
    changed (``"status"``, ``"target"``, ``"placement"``, ``"grid"``, ``"field"``, ``"mesh"``,
    ``"step"``, ``"history"`` -- replaced by the result's complete one --, ``"done"``,
    ``"log"``), so a burst of steps is drawn once.

    Attributes
    ----------
    status : ``"idle"``, ``"running"``, ``"finished"``, ``"failed"`` or ``"cancelled"``.
    stage, message, progress : the latest event's.
    target : the capped target surface (``points``, ``faces``, ``face_tags``), if streamed.
    target_volume : its volume (file units cubed), or None.
    meshes : ``"fine"``/``"coarse"`` -> :class:`MeshState`.
    mesh_level : which mesh the latest step moved.
    grid : background grid meta (``origin``, ``h``, ``shape``).
    fields : ``"g"``, ``"f"`` (n_bg,), ``"U"`` (n_bg, 3) as streamed.
    history : one row of scalars per step: the flow steps as streamed, then, once finished,
        the result's complete history (every flow step, and the snap and smooth rows).
    fit_error, facet_tags : from the ``done`` event.
    result : what the worker returned.
    error : the error text (and traceback) of a failed run.
    log : ``(level, text)`` lines.
    """

    status: str = "idle"
    stage: str = ""
    message: str = ""
    progress: float = 0.0
    target: dict[str, np.ndarray] | None = None
    target_volume: float | None = None
    meshes: dict[str, MeshState] = field(default_factory=dict)
    mesh_level: str = "fine"
    grid: dict[str, Any] | None = None
    fields: dict[str, np.ndarray] = field(default_factory=dict)
    history: list[dict[str, float]] = field(default_factory=list)
    fit_error: np.ndarray | None = None
    facet_tags: np.ndarray | None = None
    result: Any = None
    error: str = ""
    traceback: str = ""
    log: list[tuple[str, str]] = field(default_factory=list)
    changed: Signal = field(default_factory=Signal, repr=False)

    def reset(self) -> None:
        keep = self.changed
        self.__init__()  # type: ignore[misc]
        self.changed = keep
        self.changed.emit({"status", "target", "placement", "grid", "field", "mesh", "step"})

    @property
    def running(self) -> bool:
        return self.status == "running"

    @property
    def mesh(self) -> MeshState | None:
        return self.meshes.get(self.mesh_level)

    def apply(self, messages: Iterable[Any]) -> set[str]:
        """Apply worker messages (see :mod:`lvstudio.gui.runner`); emits and returns aspects."""
        aspects: set[str] = set()
        for msg in messages:
            aspects |= self._apply_one(msg)
        if aspects:
            self.changed.emit(aspects)
        return aspects

    def _apply_one(self, msg) -> set[str]:
        kind = msg.kind
        if kind == "started":
            self.status = "running"
            return {"status"}
        if kind == "warning" and msg.event is None:
            self.log.append(("warning", msg.text))
            return {"log"}
        if kind in ("stage", "step", "warning"):
            return self._apply_event(msg.event)
        if kind == "finished":
            self.status, self.result, self.progress = "finished", msg.result, 1.0
            full = getattr(msg.result, "history", None)
            if full:
                # A busy consumer may have been sent only the newest of some steps: the
                # result's history has every one.
                self.history = [dict(row) for row in full]
            return {"status", "done", "history"}
        if kind == "cancelled":
            self.status, self.message = "cancelled", "cancelled"
            self.log.append(("warning", "run cancelled"))
            return {"status", "log"}
        if kind == "error":
            self.status, self.error, self.traceback = "failed", msg.text, msg.traceback
            self.message = msg.text
            self.log.append(("error", msg.text))
            return {"status", "log"}
        return set()

    def _apply_event(self, ev) -> set[str]:
        self.stage, self.message, self.progress = ev.stage, ev.message, ev.progress
        aspects = {"status"}
        self.log.append((ev.level, ev.message))
        aspects.add("log")
        a = ev.arrays
        if ev.stage == "target":
            self.target = {k: a[k] for k in ("points", "faces", "face_tags") if k in a}
            self.target_volume = ev.scalars.get("target_volume", self.target_volume)
            aspects.add("target")
        elif ev.stage == "placement":
            self.meshes = {"fine": MeshState(a["points"], a["tets"], a["facets"])}
            if "coarse_points" in a:
                self.meshes["coarse"] = MeshState(
                    a["coarse_points"], a["coarse_tets"], a["coarse_facets"]
                )
            self.mesh_level = "coarse" if "coarse" in self.meshes else "fine"
            aspects |= {"placement", "mesh"}
        elif ev.stage == "background":
            self.grid = dict(ev.meta)
            self.fields = {}
            aspects.add("grid")
        elif ev.stage in ("distance", "edge_map", "gvf"):
            self.fields.update(a)
            aspects.add("field")
        elif "points" in a:
            level = ev.meta.get("mesh", "fine")
            mesh = self.meshes.get(level)
            if mesh is not None:
                mesh.points = a["points"]
                mesh.quality = a.get("quality", mesh.quality)
                # The optimisation's flips change the cells (and may change the facets).
                mesh.tets = a.get("tets", mesh.tets)
                mesh.facets = a.get("facets", mesh.facets)
                self.mesh_level = level
                aspects.add("mesh")
            if ev.stage == "flow":
                self.history.append({"step": float(ev.step or 0), **dict(ev.scalars)})
                aspects.add("step")
            if ev.stage == "done":
                self.fit_error = a.get("fit_error")
                self.facet_tags = a.get("facet_tags")
                if "target_volume" in ev.scalars:
                    self.target_volume = ev.scalars["target_volume"]
                aspects.add("done")
        return aspects


# -- fitted meshes ----------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class FittedMesh:
    """A fitted volume mesh as drawn and exported: from a run's result or a written file.

    Attributes
    ----------
    points : (n, 3) float64; tets : (m, 4) int64; facets : (b, 3) int64 and facet_tags (b,).
    quality : (m,) cell quality, fit_error : (n,) boundary distance (NaN inside), if known.
    markers : tag -> name.
    report : the fit report, if known.
    source : the file it was read from, or ``""``.
    result : the pipeline's ``FitResult`` it came from, if any (what export writes).
    """

    points: np.ndarray
    tets: np.ndarray
    facets: np.ndarray
    facet_tags: np.ndarray
    quality: np.ndarray | None
    fit_error: np.ndarray | None
    markers: dict[int, str]
    report: dict | None = None
    source: str = ""
    result: Any = None

    @classmethod
    def from_result(cls, result) -> FittedMesh:
        """From the pipeline's :class:`~lvstudio.engine.pipeline.FitResult`."""
        return cls(
            result.mesh.points,
            result.mesh.tets,
            result.facets,
            result.facet_tags,
            result.quality,
            result.fit_error,
            dict(result.markers),
            result.report,
            result=result,
        )

    @classmethod
    def read(cls, path: str | Path) -> FittedMesh:
        """From a ``.vtu`` written by :func:`lvstudio.engine.writers.write_volume_mesh`."""
        import json

        import meshio

        from lvstudio.engine.writers import MARKERS_FILE

        m = meshio.read(path)
        blocks = {b.type: i for i, b in enumerate(m.cells)}
        if "tetra" not in blocks:
            raise InputError(f"{path}: no tetrahedra")
        t = blocks["tetra"]

        def cell(name, block):
            data = m.cell_data.get(name)
            return None if data is None or block is None else np.asarray(data[block])

        tri = blocks.get("triangle")
        facets = m.cells[tri].data if tri is not None else np.zeros((0, 3), dtype=np.int64)
        tags = cell("tag", tri)
        markers_file = Path(path).with_name(MARKERS_FILE)
        markers: dict[int, str] = {}
        if markers_file.exists():
            doc = json.loads(markers_file.read_text(encoding="utf-8"))
            markers = {int(k): v for k, v in doc.get("facet_tags", {}).items()}
        fit_error = m.point_data.get("fit_error")
        return cls(
            np.asarray(m.points, float),
            np.asarray(m.cells[t].data, dtype=np.int64),
            np.asarray(facets, dtype=np.int64),
            np.zeros(len(facets), np.int32) if tags is None else tags.astype(np.int32),
            cell("quality", t),
            None if fit_error is None else np.asarray(fit_error),
            markers,
            None,
            str(path),
        )
