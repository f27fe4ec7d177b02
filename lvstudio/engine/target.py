"""The fit's target: the extracted, capped, tagged LV surface and what is known about it."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

from .capping import Cap, cap_holes
from .errors import InputError
from .extract import extract_faces
from .placement import SolidMoments, solid_moments
from .surface import WALL, Surface
from .topology import surface_report


@dataclass(frozen=True, eq=False)
class Target:
    """A closed, outward-oriented LV surface whose faces are tagged wall (0) / cap k (k).

    Attributes
    ----------
    surface : the closed surface (file units), ``face_tags`` set.
    markers : tag -> name, e.g. ``{0: "wall", 1: "mitral", 2: "aortic"}``.
    caps : the caps that closed it (empty if the selection was closed already).
    moments : volume, centroid and covariance of the enclosed solid.
    selection : the face ranges / labels it was extracted by (canonical text), or ``""``.
    """

    surface: Surface
    markers: dict[int, str]
    caps: tuple[Cap, ...] = ()
    moments: SolidMoments = field(default=None)  # type: ignore[assignment]
    selection: str = ""

    def __post_init__(self):
        if self.moments is None:
            object.__setattr__(self, "moments", solid_moments(self.surface))

    @property
    def volume(self) -> float:
        """Enclosed volume, in cubic file units."""
        return self.moments.volume

    @property
    def length_scale(self) -> float:
        """``L``: the volume-equivalent diameter, the unit of every scale-free parameter."""
        return self.moments.length_scale

    def describe(self) -> dict:
        """JSON-ready summary for reports."""
        return {
            "selection": self.selection,
            "n_points": self.surface.n_points,
            "n_faces": self.surface.n_faces,
            "volume": self.volume,
            "length_scale": self.length_scale,
            "markers": {str(k): v for k, v in self.markers.items()},
            "caps": [c.to_dict() for c in self.caps],
        }


def make_target(
    surface: Surface,
    faces: str | Sequence[int] | None = None,
    labels: Sequence[int] | None = None,
    one_based: bool = False,
) -> Target:
    """Extract (by face ranges or labels; the whole surface if neither), cap, and tag.

    Raises :class:`InputError` if the result is not a single closed, manifold surface.
    """
    selection = ""
    if faces is not None or labels is not None:
        ext = extract_faces(surface, faces=faces, labels=labels, one_based=one_based)
        surface, selection = ext.surface, ext.ranges
    capped = cap_holes(surface)
    closed = capped.surface
    report = surface_report(closed)
    where = surface.path or "the surface"
    if not report.watertight:
        raise InputError(
            f"{where}: the selected faces{f' ({selection})' if selection else ''} do not make a "
            f"closed manifold surface after capping ({report.n_boundary_loops} open loops, "
            f"{report.n_non_manifold_edges} non-manifold edges)"
        )
    if report.n_components != 1:
        raise InputError(
            f"{where}: the selected faces{f' ({selection})' if selection else ''} form "
            f"{report.n_components} separate surfaces; select one ventricle"
        )
    markers = {WALL: "wall"} | {c.tag: c.name for c in capped.caps}
    return Target(closed, markers, capped.caps, selection=selection)
