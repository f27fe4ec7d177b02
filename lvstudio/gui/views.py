"""The 3D views: the heart and its selection, the background fields, the deforming template.

Each view is a titled frame around a ``pyvistaqt.QtInteractor``. Views never render on their
own: they ask a shared :class:`RenderQueue`, which renders one view per pass of the event loop
and shows the new frame on screen in a later pass, so that a burst of updates from a run costs
one render per view and input, timers and the worker poll run between renders. The views share
one camera (:class:`CameraLink`).
"""

from __future__ import annotations

import logging
import time
from collections.abc import Sequence

import numpy as np
import pyvista as pv
from PySide6 import QtCore, QtWidgets
from pyvistaqt import QtInteractor

from lvstudio.engine.atomic import atomic_path

from . import scene
from .scene import COLOURS

log = logging.getLogger(__name__)

#: Pause between two renders of the queue, ms (lets due timers and input run in between).
RENDER_GAP_MS = 40
#: A view is rendered at most once per this many ms while updates stream in (by default).
MIN_FRAME_MS = 200
#: Opacity of the unselected surface once something is selected (the LV lies inside the heart).
CONTEXT_OPACITY = 0.22
#: Triangles of the translucent context drawn behind a selection, at most.
CONTEXT_MAX_FACES = 12_000
#: The mesh views' colour maps: quality is bad at 0 (red) and good at 1 (green).
QUALITY_CMAP = "RdYlGn"
FIELD_CMAPS = {"g": "viridis", "f": "inferno", "|U|": "plasma"}
FIELD_TITLES = {"g": "distance g", "f": "edge map f", "|U|": "GVF |U|"}


def configure_pyvista() -> None:
    """Theme settings the views rely on (fast software rendering, empty meshes allowed)."""
    theme = pv.global_theme
    theme.multi_samples = 0  # MSAA costs ~8x per frame on a software rasteriser
    theme.anti_aliasing = None
    theme.allow_empty_mesh = True
    theme.font.color = "white"
    theme.font.family = "arial"
    theme.lighting = True


class RenderQueue(QtCore.QObject):
    """Renders requested views one at a time, each in its own pass of the event loop.

    Between two renders the queue waits :data:`RENDER_GAP_MS`, so timers and input that came
    due during a render run first; a view is re-rendered at most every ``view.min_frame_ms``
    (a run streams steps faster than the views need to follow).

    A render and the showing of its frame are two passes too. Rendering a view only draws into
    VTK's framebuffer; Qt then composes the view's window and sends it to the X server when it
    handles the update request the render posted, which it does before the timers due in the
    meantime. Under load the two took 50-90 and 35-80 ms, back to back: a timer waited up to
    140 ms. So the queue renders with the view's updates off and turns them back on (which
    shows the frame) from a zero timer, after the timers that came due during the render.
    """

    def __init__(self, parent=None):
        super().__init__(parent)
        self._pending: dict[View3D, None] = {}
        self._last: dict[View3D, float] = {}
        self._unshown: View3D | None = None  # rendered, its frame not on screen yet
        self._timer = QtCore.QTimer(self)
        self._timer.setSingleShot(True)
        self._timer.timeout.connect(self._next)

    def request(self, view: View3D) -> None:
        self._pending[view] = None
        if not self._timer.isActive():
            self._timer.start(0)

    def _next(self) -> None:
        if self._unshown is not None:
            self._show()
        elif self._pending:
            self._step()
        if self._unshown is not None:
            self._timer.start(0)  # show the frame once the timers due by now have run
        elif self._pending:
            self._timer.start(RENDER_GAP_MS)

    def _step(self) -> None:
        now = time.perf_counter()
        ready = [v for v in self._pending if now - self._last.get(v, -1e9) >= v.min_frame_ms / 1e3]
        if not ready:
            return
        view = ready[0]
        if view._dirty:
            # Update the scene in this pass, render it in the next one: each pass stays
            # short, and the timers due in between run.
            view.sync()
            return
        del self._pending[view]
        view.plotter.setUpdatesEnabled(False)  # the render posts no repaint (see the class)
        self._unshown = view
        view.render_now()
        self._last[view] = time.perf_counter()

    def _show(self) -> None:
        """Put the last rendered frame on screen (re-enabling updates repaints the view)."""
        view, self._unshown = self._unshown, None
        view.plotter.setUpdatesEnabled(True)

    def flush(self) -> None:
        """Render everything pending now and show it (before a screenshot)."""
        if self._unshown is not None:
            self._show()
        while self._pending:
            view = next(iter(self._pending))
            del self._pending[view]
            view.render_now()
            self._last[view] = time.perf_counter()

    def stop(self) -> None:
        """Drop what is pending and render nothing more (the window is closing)."""
        self._pending.clear()
        self._timer.stop()
        if self._unshown is not None:
            self._show()

    @property
    def idle(self) -> bool:
        """Nothing left to render or to show."""
        return not self._pending and self._unshown is None


class Interactor(QtInteractor):
    """pyvistaqt's interactor without QWidget's repaint on a focus change.

    A view draws no focus frame, but QWidget repaints on focus in and out, and a paint that
    VTK did not ask for re-renders the scene (pyvistaqt cannot tell that nothing changed):
    activating the window, whose first view has the focus, cost a full render of the heart
    (43-50 ms measured) in the same pass as the first repaint of a run started with F5.
    """

    def focusInEvent(self, event) -> None:  # noqa: N802 (Qt's name)
        event.accept()

    def focusOutEvent(self, event) -> None:  # noqa: N802
        event.accept()


class View3D(QtWidgets.QFrame):
    """A titled 3D view: a header (title, options, save image) above a QtInteractor."""

    screenshot_requested = QtCore.Signal(object)
    #: This view is re-rendered at most once per this many ms while updates stream in.
    min_frame_ms = MIN_FRAME_MS

    def __init__(self, title: str, queue: RenderQueue, parent=None):
        super().__init__(parent)
        self.setObjectName(f"view_{title.lower().replace(' ', '_')}")
        self.setFrameShape(QtWidgets.QFrame.Shape.StyledPanel)
        self._queue = queue
        layout = QtWidgets.QVBoxLayout(self)
        layout.setContentsMargins(2, 2, 2, 2)
        layout.setSpacing(2)
        self.header = QtWidgets.QHBoxLayout()
        self.header.setContentsMargins(4, 0, 4, 0)
        label = QtWidgets.QLabel(f"<b>{title}</b>")
        self.header.addWidget(label)
        self.header.addStretch(1)
        layout.addLayout(self.header)
        self.plotter = Interactor(self, auto_update=False, multi_samples=0)
        self.plotter.setAcceptDrops(False)  # files dropped anywhere open in the main window
        # A native child window: its GL compositing stays inside it. Without one, every render
        # and every label or progress repaint made Qt recompose the whole 1600x1000 window in
        # software GL (70-135 ms measured during a fit, 13 ms median with native views).
        self.plotter.setAttribute(QtCore.Qt.WidgetAttribute.WA_NativeWindow)
        self.plotter.iren.clear_key_event_callbacks()  # no 'q' closing the view, etc.
        self.plotter.set_background(COLOURS["background_bottom"], top=COLOURS["background_top"])
        # One headlight instead of pyvista's five-light kit: every fragment pays for every light
        # on a software rasteriser, and a camera light shades the heart as well.
        self.plotter.remove_all_lights()
        self.plotter.add_light(pv.Light(light_type="headlight"))
        # Translucent context (the heart around the LV, the target around the template) is
        # blended in draw order: order-independent translucency takes extra full-screen passes,
        # which doubled the cost of a frame here; the context needs no exact ordering.
        self.plotter.renderer.SetUseOIT(False)
        self.plotter.enable_trackball_style()
        layout.addWidget(self.plotter, 1)
        self._hint = None
        self._dirty: set[str] = set()
        self._closed = False
        self.title = title
        shot = QtWidgets.QToolButton(self)
        shot.setIcon(self.style().standardIcon(QtWidgets.QStyle.StandardPixmap.SP_DialogSaveButton))
        shot.setAutoRaise(True)
        shot.setToolTip(f"Save an image of the {title} view (PNG)")
        shot.clicked.connect(lambda: self.screenshot_requested.emit(self))
        self._tail = [shot]

    def finish_header(self) -> None:
        """Put the screenshot button last (call after subclasses added their options)."""
        for w in self._tail:
            self.header.addWidget(w)

    def add_option(self, widget: QtWidgets.QWidget) -> QtWidgets.QWidget:
        self.header.addWidget(widget)
        return widget

    def set_hint(self, text: str) -> None:
        """A short text in the view's corner ('' hides it)."""
        self._show_hint(text)
        self.request_render()

    def _show_hint(self, text: str) -> None:
        # One text actor per view whose text changes: removing and adding it took 3 ms per
        # view (10-19 ms with the CPU shared), three times in the pass that starts a run.
        if self._hint is None:
            self._hint = self.plotter.add_text(
                text, position="upper_left", font_size=9, color="#d8dee9", name="hint", render=False
            )
        else:
            self._hint.set_text("upper_left", text)
        self._hint.SetVisibility(bool(text))

    def request_render(self) -> None:
        if not self._closed:
            self._queue.request(self)

    def _defer(self, *what: str) -> None:
        """Note what changed; :meth:`sync` applies it just before the next render."""
        self._dirty.update(what)
        self.request_render()

    def sync(self) -> None:
        """Apply the deferred updates (subclasses); called by :meth:`render_now`."""
        self._dirty.clear()

    def render_now(self) -> None:
        if self._closed:
            return
        if self._dirty:
            self.sync()
        if self.plotter.isVisible():
            self.plotter.render()

    def image(self) -> np.ndarray:
        """(h, w, 3) uint8: what the view shows now."""
        self.render_now()
        return self.plotter.screenshot(return_img=True)

    def save_image(self, path) -> None:
        """Write the view as PNG, atomically."""
        self.render_now()
        with atomic_path(path) as tmp:
            self.plotter.screenshot(str(tmp))

    def shutdown(self) -> None:
        # A closed plotter has dropped its actors and scalar bars: a late update must not
        # reach it (a queued recolour of the closed view raised in the next window's loop).
        self._closed = True
        self._dirty.clear()
        self.plotter.close()


class CameraLink:
    """Makes views share the first view's camera and re-render when it moves."""

    def __init__(self, views: Sequence[View3D]):
        self.views = list(views)
        self.camera = self.views[0].plotter.renderer.camera
        for v in self.views[1:]:
            v.plotter.renderer.camera = self.camera
        self._last = None
        self.camera.AddObserver("ModifiedEvent", self._moved)

    def _key(self):
        c = self.camera
        return (
            c.GetPosition(),
            c.GetFocalPoint(),
            c.GetViewUp(),
            c.GetViewAngle(),
            c.GetParallelScale(),
            c.GetParallelProjection(),
        )

    def _moved(self, *_):
        # Rendering resets the clipping range, which modifies the camera too: only a real
        # move re-renders the other views, else the views would keep re-rendering each other.
        key = self._key()
        if key == self._last:
            return
        self._last = key
        for v in self.views:
            if not v.plotter.underMouse():  # the view being dragged renders itself
                v.request_render()

    def look_at(self, bounds, direction=(1.0, -1.0, 0.6), up=(0.0, 0.0, 1.0)) -> None:
        """Point the shared camera at ``bounds (6,)`` from ``direction``."""
        lo = np.array(bounds[0::2], float)
        hi = np.array(bounds[1::2], float)
        centre = 0.5 * (lo + hi)
        radius = 0.5 * float(np.linalg.norm(hi - lo)) or 1.0
        d = np.asarray(direction, float)
        d /= np.linalg.norm(d)
        c = self.camera
        c.SetFocalPoint(*centre)
        # The bounding sphere fits the view's height (the narrower side of a wide view).
        distance = radius / np.sin(np.radians(c.GetViewAngle() / 2))
        c.SetPosition(*(centre + d * distance))
        c.SetViewUp(*up)
        c.OrthogonalizeViewUp()
        for v in self.views:
            v.plotter.renderer.ResetCameraClippingRange()
            v.request_render()


class HeartView(View3D):
    """The opened surface, the selected faces on top, and the selection's caps.

    Double-click a surface to select its part (the component under the cursor); double-click
    the same place again to go one surface deeper (the LV cavity lies inside the myocardium).
    Shift adds, Ctrl removes.
    """

    picked = QtCore.Signal(int, str)  # triangle index, "replace" | "add" | "remove"

    def __init__(self, queue: RenderQueue, parent=None):
        super().__init__("Heart", queue, parent)
        self.context_box = self.add_option(QtWidgets.QCheckBox("context"))
        self.context_box.setChecked(True)
        self.context_box.setToolTip(
            "Show the unselected surface (translucent once a part is selected)"
        )
        self.context_box.toggled.connect(self._restyle)
        self.finish_header()
        self.points: np.ndarray | None = None
        self.faces: np.ndarray | None = None
        self.component: np.ndarray | None = None
        self.mask: np.ndarray | None = None
        self._context = None
        self._selected = None
        self._caps = None
        self._last_click: tuple[int, int] | None = None
        self._depth = 0
        self.plotter.installEventFilter(self)
        self.set_hint("Open a heart model: File > Open (Ctrl+O) or drop files here")

    # -- drawing ----------------------------------------------------------------------------

    def set_surface(
        self, points: np.ndarray, faces: np.ndarray, component: np.ndarray, keep_camera: bool
    ) -> None:
        """Show a newly loaded surface (``points (n, 3)``, ``faces (k, 3)``).

        ``component (k,)`` is each triangle's part label, for picking.
        """
        self.points, self.faces, self.component = points, faces, component
        self.mask = np.zeros(len(faces), dtype=bool)
        self._context = scene.triangles(points, faces)
        self._selected = scene.triangles(points, faces[:0])
        self._caps = pv.PolyData()
        p = self.plotter
        self._context_actor = draw(
            p, self._context, "context", color=COLOURS["context"], specular=0.2
        )
        # Behind a selection the surface is only translucent context: a coarser copy of it,
        # front faces only, renders several times faster on a software rasteriser.
        light = scene.coarse_copy(self._context, CONTEXT_MAX_FACES)
        self._light_actor = draw(
            p,
            light,
            "context_light",
            color=COLOURS["context"],
            opacity=CONTEXT_OPACITY,
            culling="back",
        )
        draw(p, self._selected, "selection", color=COLOURS["selection"], specular=0.3)
        draw(p, self._caps, "caps", color=COLOURS["cap"])
        self.set_hint("")
        self._restyle()
        if not keep_camera:
            p.reset_camera(render=False)

    def show_selection(self, mask: np.ndarray) -> None:
        """Highlight the triangles where ``mask (k,)`` is true."""
        if self.faces is None:
            return
        self.mask = mask
        scene.set_triangles(self._selected, self.faces[mask])
        self._restyle()

    def show_caps(self, points: np.ndarray | None, faces: np.ndarray | None) -> None:
        """Draw the caps of the selection's capped preview (``None`` clears them)."""
        if self._caps is None:
            return
        if points is None or faces is None or len(faces) == 0:
            self._caps.copy_from(pv.PolyData())
        else:
            self._caps.copy_from(scene.triangles(points, faces))
        self.request_render()

    def _restyle(self, *_):
        if self._context is None:
            return
        selected = self.mask is not None and bool(self.mask.any())
        shown = self.context_box.isChecked()
        self._context_actor.SetVisibility(shown and not selected)
        self._light_actor.SetVisibility(shown and selected)
        self.request_render()

    def selection_bounds(self) -> list[float] | None:
        """``[x0, x1, y0, y1, z0, z1]`` of the selected triangles (None if none)."""
        if self.mask is None or not self.mask.any():
            return None
        p = self.points[np.unique(self.faces[self.mask])]
        lo, hi = p.min(axis=0), p.max(axis=0)
        return [lo[0], hi[0], lo[1], hi[1], lo[2], hi[2]]

    # -- picking ----------------------------------------------------------------------------

    def ray(self, x: float, y: float) -> tuple[np.ndarray, np.ndarray]:
        """World-space origin and unit direction of the ray through display pixel ``(x, y)``.

        Display coordinates are VTK's: origin at the bottom left, in render-window pixels.
        """
        ren = self.plotter.renderer
        ends = []
        for z in (0.0, 1.0):
            ren.SetDisplayPoint(x, y, z)
            ren.DisplayToWorld()
            w = np.array(ren.GetWorldPoint(), float)
            ends.append(w[:3] / w[3])
        d = ends[1] - ends[0]
        return ends[0], d / np.linalg.norm(d)

    def hits(self, x: float, y: float) -> np.ndarray:
        """Triangles under display pixel ``(x, y)``, nearest first, one per part crossed."""
        if self.faces is None:
            return np.zeros(0, dtype=np.int64)
        o, d = self.ray(x, y)
        tri, t = ray_triangles(o, d, self.points, self.faces)
        return tri[np.argsort(t, kind="stable")]

    def pick(self, x: float, y: float, mode: str = "replace") -> int | None:
        """Pick at display pixel ``(x, y)``; repeated picks at one place go one part deeper.

        Hits on the far side of a part already crossed are skipped (``component``: the part
        label of every triangle). Emits :attr:`picked` and returns the triangle (or None).
        """
        hits = self.hits(x, y)
        if hits.size and self.component is not None:
            _, first = np.unique(self.component[hits], return_index=True)
            hits = hits[np.sort(first)]
        here = (round(x / 4), round(y / 4))
        self._depth = self._depth + 1 if here == self._last_click else 0
        self._last_click = here
        if hits.size == 0:
            return None
        tri = int(hits[self._depth % hits.size])
        self.picked.emit(tri, mode)
        return tri

    def eventFilter(self, obj, event):  # noqa: N802 (Qt's name)
        double = QtCore.QEvent.Type.MouseButtonDblClick
        if (
            obj is self.plotter
            and event.type() == double
            and event.button() == QtCore.Qt.MouseButton.LeftButton
        ):
            mods = event.modifiers()
            mode = "replace"
            if mods & QtCore.Qt.KeyboardModifier.ShiftModifier:
                mode = "add"
            elif mods & QtCore.Qt.KeyboardModifier.ControlModifier:
                mode = "remove"
            ratio = self.plotter.devicePixelRatioF()
            pos = event.position()
            self.pick(pos.x() * ratio, (self.plotter.height() - pos.y()) * ratio, mode)
            return True
        return super().eventFilter(obj, event)


def ray_triangles(origin, direction, points, faces) -> tuple[np.ndarray, np.ndarray]:
    """Triangles hit by a ray (Möller–Trumbore, all at once) and the ray parameter of each hit.

    Returns ``(triangles (h,) int64, t (h,) float64)`` for hits in front of the origin.
    """
    a = points[faces[:, 0]]
    e1 = points[faces[:, 1]] - a
    e2 = points[faces[:, 2]] - a
    p = np.cross(direction, e2)
    det = np.einsum("ij,ij->i", e1, p)
    ok = np.abs(det) > 1e-300
    inv = np.divide(1.0, det, out=np.zeros_like(det), where=ok)
    s = origin - a
    u = np.einsum("ij,ij->i", s, p) * inv
    q = np.cross(s, e1)
    v = (q @ direction) * inv
    t = np.einsum("ij,ij->i", e2, q) * inv
    hit = ok & (u >= 0) & (v >= 0) & (u + v <= 1) & (t > 0)
    idx = np.flatnonzero(hit)
    return idx, t[idx]


class FieldView(View3D):
    """The background fields on a movable plane: g or f as colour, GVF arrows, the outlines.

    Drag the plane (its normal arrow rotates it); the linked field view and the mesh view's
    cut follow. Updates are stored and applied just before the view renders (:meth:`sync`),
    so a burst of events costs one update per view.
    """

    plane_changed = QtCore.Signal(object, object)  # origin (3,), normal (3,)
    #: Only the template's outline changes from step to step here: follow it less often.
    min_frame_ms = 2 * MIN_FRAME_MS

    def __init__(self, queue: RenderQueue, title: str, field: str, arrows: bool, parent=None):
        super().__init__(title, queue, parent)
        self.field_box = self.add_option(QtWidgets.QComboBox())
        for key, name in FIELD_TITLES.items():
            self.field_box.addItem(name, key)
        self.field_box.setCurrentIndex(list(FIELD_TITLES).index(field))
        self.field_box.setToolTip("Which background field colours the plane")
        self.field_box.currentIndexChanged.connect(lambda *_: self._defer("plane"))
        self.glyph_box = self.add_option(QtWidgets.QCheckBox("arrows"))
        self.glyph_box.setToolTip(
            "Arrows of the gradient vector flow U at grid vertices near "
            "the plane (every k-th vertex, so that they stay readable)"
        )
        self.glyph_box.setChecked(arrows)
        self.glyph_box.toggled.connect(lambda *_: self._defer("plane"))
        self.finish_header()
        self.grid_image: pv.ImageData | None = None
        self.origin = np.zeros(3)
        self.normal = np.array([1.0, 0.0, 0.0])
        self._widget = None
        self._grid_meta = None
        self.n_arrows = 0
        self._fields: dict[str, np.ndarray] = {}
        self._target = None
        self._template = None
        self._cuts = {"target": pv.PolyData(), "template": pv.PolyData()}
        for key, colour in (("target", "#ffffff"), ("template", COLOURS["template"])):
            draw(
                self.plotter,
                self._cuts[key],
                f"{key}_cut",
                color=colour,
                line_width=2.5,
                lighting=False,
            )
        # The plane widget is made now, hidden, and only placed on each run's grid: making one
        # costs a few renders, which a run's first field event should not wait for.
        self._widget = self.plotter.add_plane_widget(
            self._plane_moved,
            normal=tuple(self.normal),
            origin=(0.5, 0.5, 0.5),
            bounds=(0.0, 1.0, 0.0, 1.0, 0.0, 1.0),
            factor=1.0,
            color="#8fa1b3",
            outline_translation=False,
            interaction_event="end",
        )
        self._enable_widget(False)
        self.set_hint("Background fields appear here while a fit runs")

    @property
    def field(self) -> str:
        return self.field_box.currentData()

    def clear(self) -> None:
        """Forget the last run; its actors go in the next :meth:`sync`.

        Removing them here cost 10-13 ms per view in start_fit, the key press of F5, which
        the window's repaint follows in the same pass of the event loop.
        """
        self.grid_image = None
        self._grid_meta = None
        self._fields = {}
        self._target = self._template = None
        self._dirty.clear()  # the last run's pending updates
        self._defer("clear")
        self.set_hint("Background fields appear here while a fit runs")

    def _remove_run(self) -> None:
        """Remove what the last run drew (see :meth:`clear`)."""
        self._enable_widget(False)  # kept, and placed again on the next grid
        for cut in self._cuts.values():
            cut.copy_from(pv.PolyData())
        for name in ("slice", "arrows", "target"):
            self.plotter.remove_actor(name, render=False)
        _remove_scalar_bars(self.plotter)

    def set_target(self, points: np.ndarray, faces: np.ndarray) -> None:
        self._target = scene.triangles(points, faces)
        self._defer("target")

    def set_template(self, points: np.ndarray, facets: np.ndarray) -> None:
        """The template's boundary, drawn where the plane cuts it."""
        if self._template is None or self._template.n_cells != len(facets):
            self._template = scene.triangles(points, facets)
        else:
            self._template.points = points
        self._defer("template")

    def set_grid(self, origin, h: float, shape) -> None:
        """A new background grid (the ``background`` event): the plane through its middle."""
        self._grid_meta = (origin, h, shape)
        self._fields = {}
        self._defer("grid")

    def set_field(self, name: str, values: np.ndarray) -> None:
        """Background vertex values from an event: ``g``/``f`` (n_bg,) or ``U`` (n_bg, 3)."""
        self._fields[name] = values
        self._defer("field")

    def set_plane(self, origin, normal, emit: bool = True) -> None:
        """Move the plane (as if dragged; ``emit=False`` for a plane moved in a linked view)."""
        self._widget.SetOrigin(*map(float, origin))
        self._widget.SetNormal(*map(float, normal))
        self._plane_moved(normal, origin, emit)

    def _plane_moved(self, normal, origin, emit: bool = True) -> None:
        self.normal = np.asarray(normal, float)
        self.origin = np.asarray(origin, float)
        self._defer("plane")
        if emit:
            self.plane_changed.emit(self.origin.copy(), self.normal.copy())

    def sync(self) -> None:
        d = self._dirty
        if "clear" in d:
            self._remove_run()
        if "grid" in d and self._grid_meta is not None:
            self._build_grid(*self._grid_meta)
            d |= {"field", "plane"}
        if "field" in d and self.grid_image is not None:
            for name, values in self._fields.items():
                data = scene.to_image_order(values, self.grid_image.dimensions)
                self.grid_image.point_data[name] = data
                if name == "U":
                    self.grid_image.point_data["|U|"] = np.linalg.norm(data, axis=1)
            self._fields = {}
            d.add("plane")
        if "target" in d and self._target is not None:
            draw_target(self.plotter, self._target, opacity=0.12)
        if "plane" in d:
            self._draw_plane()
        for key, mesh in (("target", self._target), ("template", self._template)):
            if mesh is not None and ({"plane", key} & d):
                cut = mesh.slice(normal=tuple(self.normal), origin=tuple(self.origin))
                self._cuts[key].copy_from(cut)
        d.clear()

    def _build_grid(self, origin, h: float, shape) -> None:
        self.grid_image = scene.grid_image(origin, h, shape)
        self._show_hint("")
        self.origin = np.array(self.grid_image.center)
        self._widget.PlaceWidget(self.grid_image.bounds)
        self._widget.SetOrigin(*self.origin)
        self._widget.SetNormal(*self.normal)
        self._enable_widget(True)
        self.plane_changed.emit(self.origin.copy(), self.normal.copy())

    def _enable_widget(self, on: bool) -> None:
        """Show or hide the plane widget without the render a VTK widget does when (dis)abled.

        The view is rendered from the queue anyway; that extra render ran inside the sync pass
        of a run's first grid (the pass took 30-45 ms, and the frame was composed right after).
        """
        iren = self.plotter.iren.interactor
        iren.EnableRenderOff()
        try:
            self._widget.SetEnabled(on)
        finally:
            iren.EnableRenderOn()

    def _draw_plane(self) -> None:
        p = self.plotter
        img = self.grid_image
        field = self.field
        if img is not None and field in img.point_data:
            cut = img.slice(normal=tuple(self.normal), origin=tuple(self.origin))
            values = np.asarray(img.point_data[field])
            lo, hi = float(values.min()), float(values.max())
            draw(
                p,
                cut,
                "slice",
                scalars=field,
                cmap=FIELD_CMAPS[field],
                clim=(0.0 if lo >= 0 else lo, hi if hi > max(lo, 0.0) else 1.0),
                lighting=False,
                scalar_bar_args=_bar_args(FIELD_TITLES[field]),
            )
        else:
            p.remove_actor("slice", render=False)
            _remove_scalar_bars(p)
        if img is not None and "U" in img.point_data and self.glyph_box.isChecked():
            draw(p, self._arrows(img), "arrows", color="#f2f2f2")
        else:
            p.remove_actor("arrows", render=False)

    def _arrows(self, img: pv.ImageData) -> pv.PolyData:
        """Arrows at every ``stride``-th grid vertex within half a stride of the plane."""
        stride = scene.glyph_stride(img.dimensions)
        ids, pts = scene.sampled_vertices(img.origin, img.spacing[0], img.dimensions, stride)
        near = np.abs((pts - self.origin) @ self.normal) <= 0.5 * stride * img.spacing[0]
        self.n_arrows = int(near.sum())
        sample = pv.PolyData(pts[near])
        sample.point_data["U"] = np.asarray(img.point_data["U"])[ids[near]]
        return scene.arrows(sample, "U", 0.9 * stride * img.spacing[0])


class MeshView(View3D):
    """The deforming template, cut along the field view's plane, coloured by cell quality.

    At the end of a fit it is coloured by the fit error of its boundary vertices instead (the
    combo box switches back). Like the field views, updates are applied just before rendering.
    """

    def __init__(self, queue: RenderQueue, parent=None):
        super().__init__("Mesh", queue, parent)
        self.colour_box = self.add_option(QtWidgets.QComboBox())
        self.colour_box.addItem("cell quality", "quality")
        self.colour_box.addItem("fit error", "fit_error")
        self.colour_box.setToolTip(
            "Colour the template by its cells' mean-ratio quality, or by "
            "the distance of its boundary to the target (after the fit)"
        )
        self.colour_box.currentIndexChanged.connect(lambda *_: self._defer("colour"))
        self.cut_box = self.add_option(QtWidgets.QCheckBox("cut"))
        self.cut_box.setChecked(True)
        self.cut_box.setToolTip("Show only the cells behind the field views' plane")
        self.cut_box.toggled.connect(lambda *_: self._defer("topology"))
        self.finish_header()
        self.points: np.ndarray | None = None
        self.tets: np.ndarray | None = None
        self.quality: np.ndarray | None = None
        self.fit_error: np.ndarray | None = None
        self.origin = np.zeros(3)
        self.normal = np.array([1.0, 0.0, 0.0])
        self._kept = np.zeros(0, dtype=np.int64)
        self._target = None
        # What is drawn: the surface of the cells the cut keeps, whose points a step updates in
        # place (see sync), and the kept cell behind each of its triangles.
        self._surface: pv.PolyData | None = None
        self._face_cell = np.zeros(0, dtype=np.int64)
        self._shown = ""
        self._plane_set = False
        self.set_hint("The template appears here when a fit starts")

    def clear(self) -> None:
        self.points = self.tets = self.quality = self.fit_error = None
        self._surface = None
        self._target = None
        self._shown = ""
        self._plane_set = False
        for name in ("mesh", "target"):
            self.plotter.remove_actor(name, render=False)
        _remove_scalar_bars(self.plotter)
        self.colour_box.setCurrentIndex(0)
        self._dirty.clear()
        self.set_hint("The template appears here when a fit starts")

    def set_target(self, points: np.ndarray, faces: np.ndarray) -> None:
        self._target = scene.triangles(points, faces)
        self._defer("target")

    def set_mesh(self, points: np.ndarray, tets: np.ndarray, quality: np.ndarray | None) -> None:
        """Show a mesh; with the connectivity already shown only the points move."""
        same = self.tets is not None and (
            self.tets is tets or (self.tets.shape == tets.shape and np.array_equal(self.tets, tets))
        )
        self.points, self.quality = np.asarray(points, float), quality
        if not same:
            self.tets = tets
            self.fit_error = None
            if not self._plane_set:  # no field view has placed its plane: cut through the middle
                self.origin = self.points.mean(axis=0)
            self._defer("topology")
        else:
            self._defer("points")

    def set_fit_error(self, fit_error: np.ndarray | None) -> None:
        self.fit_error = fit_error
        if fit_error is not None:
            self.colour_box.setCurrentIndex(1)
        self._defer("colour")

    def set_clip(self, origin, normal) -> None:
        self.origin, self.normal = np.asarray(origin, float), np.asarray(normal, float)
        self._plane_set = True
        self._defer("topology")

    @property
    def surface(self) -> pv.PolyData | None:
        """The drawn surface of the cells the cut keeps (all of the mesh's points, coloured
        by :attr:`colour`), or ``None`` before a mesh."""
        return self._surface

    @property
    def colour(self) -> str:
        """What the mesh is coloured by now: ``"quality"`` or ``"fit error"``."""
        if self.colour_box.currentData() == "fit_error" and self.fit_error is not None:
            return "fit error"
        return "quality"

    def sync(self) -> None:
        d = self._dirty
        if "target" in d and self._target is not None:
            draw_target(self.plotter, self._target, opacity=0.15)
        if self.tets is not None:
            if "topology" in d or self._surface is None:
                if self.cut_box.isChecked():
                    self._kept = scene.half_space_cells(
                        self.points, self.tets, self.origin, self.normal
                    )
                else:
                    self._kept = np.arange(len(self.tets))
                # Drawing the kept cells had VTK extract their surface at every render after
                # a step (a third of the mesh view's render); the cut's surface only changes
                # with the cells kept.
                faces, self._face_cell = scene.boundary_faces(self.tets[self._kept])
                surface = scene.triangles(self.points, faces)
                if self._surface is None:
                    self._surface = surface
                else:
                    # In place: the drawn actor and its scalar bar stay (re-adding them made
                    # a moved cut cost 45-55 ms under load).
                    self._surface.copy_from(surface)
                self._show_hint("")
            elif "points" in d:
                self._surface.points = self.points
            self._colour()
        d.clear()

    def _colour(self) -> None:
        name = self.colour
        if name == "fit error":
            self._surface.point_data["fit error"] = self.fit_error
            # From 0, and at least 1 % of the mesh's size: a fit to round-off looks uniform
            # instead of showing its noise at full contrast.
            floor = 0.01 * float(np.linalg.norm(np.ptp(self.points, axis=0)))
            clim, cmap = (0.0, max(_finite_range(self.fit_error)[1], floor)), "cividis"
        else:
            q = self.quality[self._kept] if self.quality is not None else np.ones(len(self._kept))
            self._surface.cell_data["quality"] = q[self._face_cell]
            clim, cmap = (0.0, 1.0), QUALITY_CMAP
        if self._shown != name:
            _remove_scalar_bars(self.plotter)
            draw(
                self.plotter,
                self._surface,
                "mesh",
                scalars=name,
                cmap=cmap,
                clim=clim,
                show_edges=True,
                edge_color="#4a5060",
                line_width=0.5,
                nan_color="#9aa0a6",
                scalar_bar_args=_bar_args(name, "%.2f" if name == "quality" else "%.2e"),
            )
            self._shown = name
        elif name == "fit error":
            self.plotter.update_scalar_bar_range(clim, name)


def draw(plotter, mesh, name: str, **kw):
    """Add (or replace) the actor ``name``: no render, no camera reset, not pickable."""
    kw.setdefault("pickable", False)
    return plotter.add_mesh(mesh, name=name, render=False, reset_camera=False, **kw)


def draw_target(plotter, target, opacity: float):
    """The capped target surface as the translucent, back-face-culled actor ``target``."""
    draw(plotter, target, "target", color=COLOURS["target"], opacity=opacity, culling="back")


def _bar_args(title: str, fmt: str = "%.2g") -> dict:
    return {
        "title": title,
        "vertical": True,
        "position_x": 0.84,
        "position_y": 0.1,
        "height": 0.7,
        "width": 0.04,
        "fmt": fmt,
        "label_font_size": 10,
        "title_font_size": 11,
        "render": False,
    }


def _finite_range(values: np.ndarray) -> tuple[float, float]:
    v = values[np.isfinite(values)]
    if v.size == 0:
        return 0.0, 1.0
    lo, hi = float(v.min()), float(v.max())
    return (lo, hi) if hi > lo else (lo, lo + 1.0)


def _remove_scalar_bars(plotter) -> None:
    for title in list(plotter.scalar_bars.keys()):
        plotter.remove_scalar_bar(title, render=False)
