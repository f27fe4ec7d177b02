"""A synthetic beating whole heart: surface parts in millimetres, one connectivity for all frames.

The phantom stands in for patient data (a whole-heart segmentation exported as one ``.off`` per
frame, the LV endocardium one contiguous face-index range given in the header) wherever a test
needs known answers: volumes, ejection fraction, orifice sizes, rim angles, face ranges.

Geometry at end-diastole, in the *heart frame*: long axis +z from the apex to the base, the
LV cavity centre at the origin, the mitral orifice towards -x, the aortic orifice towards +x,
the right heart towards -y.

* **LV endocardium**, the blood-pool wall of the left ventricle, open at the mitral and the
  aortic orifice. It is the zero level set of a smooth union of signed-distance estimates: a
  body (a superellipsoid of revolution with elliptic sections), one cylinder per orifice (a
  short annulus / outflow tract, so that the wall near each orifice runs along its axis) and a
  filling that turns the gap between the two cylinders into a narrow ridge a few mm below the
  rims (the aorto-mitral curtain). A level set cannot intersect itself. Each orifice is cut
  at a rim whose height varies as ``saddle cos 2(φ - phase)`` around the axis (a saddle, not
  planar); the top of each cylinder is then flared by an ambient diffeomorphism (a push away
  from the axis, monotone in the distance to it) into a lip that meets the cap at the
  orifice's ``rim_angle``, the interior dihedral angle of the capped cavity along the rim.
* **LV epicardium** (open at the base), **left atrium**, **right atrium** and **right
  ventricle** (closed) are level sets too, the **aorta** a swept tube open at both ends. None
  reaches the LV cavity: the epicardium encloses it, the atria and the aorta sit above the
  orifices with a gap, the right ventricle is cut out of the epicardial solid grown by a gap.

Each part is meshed once: a spherical Delaunay triangulation of rim vertices, ridge seeds and
a few seed directions, seen from a centre inside the part, is refined by long-edge splits,
Delaunay edge flips measured in 3-D and tangential smoothing towards a target edge length, the
vertices projected back onto the level set (Newton) and the rim vertices fixed. Triangles
that would fold (whose normal disagrees with the level set's) are refused.

Motion: a contraction state ``s(t)`` (0 at end-diastole, 1 at end-systole; a cosine ejection,
then rapid filling, diastasis and the atrial kick back to 0 at the end of the period) drives a
diffeomorphism of space about the LV long axis: the base descends towards the fixed apex
(longitudinal shortening), each section contracts radially by a fraction that grows from the
base to the apex (so the end-systolic cavity is elongated, with a narrow apex), and sections
rotate by an angle linear along the axis (twist). The epicardium contracts less than the
endocardium (the wall thickens); the right ventricle follows the epicardium and its free wall
moves in; the atria and the aorta move with their orifices, the atria filling while the
ventricle ejects. Every frame is the same mesh moved by these maps, so all frames share one
connectivity, and the LV's parts stay disjoint. The LV endocardium's triangles are shaped
for the state ``s = 0.7`` so that they stay good both at end-diastole and at end-systole.
Finally the heart frame is placed in scanner-like coordinates by a fixed rotation and
translation.

Everything is deterministic: no random numbers, stable sorts, fixed iteration counts.
"""

from __future__ import annotations

import functools
import itertools
import logging
import math
from collections.abc import Callable, Iterator
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
from scipy.spatial import ConvexHull, cKDTree

from .capping import triangle_angles
from .errors import ParameterError
from .offio import write_off
from .surface import Surface
from .topology import boundary_cycles, edge_table

log = logging.getLogger(__name__)

#: Part names in file order; the LV endocardium is neither the first nor the last part.
PARTS = (
    "lv_epicardium",
    "left_atrium",
    "lv_endocardium",
    "right_atrium",
    "right_ventricle",
    "aorta",
)

#: How the file header describes each part.
PART_DESCRIPTIONS = {
    "lv_epicardium": "LV myocardium, epicardial side (open at the base)",
    "left_atrium": "left atrium blood pool (closed)",
    "lv_endocardium": "LV endocardium (open: mitral and aortic orifices)",
    "right_atrium": "right atrium blood pool (closed)",
    "right_ventricle": "right ventricle blood pool (closed)",
    "aorta": "aorta (open tube)",
}

#: Significant digits of the coordinates in the written files (0.01 mm at 100-999 mm).
OFF_PRECISION = 5


# ---------------------------------------------------------------------------------------------
# Parameters


@dataclass(frozen=True)
class Orifice:
    """One valve orifice of the LV endocardium: a short tube from the cavity up to its rim.

    Attributes
    ----------
    radius : radius of the rim, mm.
    tilt : angle between the orifice axis and the LV long axis, degrees.
    azimuth : direction of that tilt around the long axis, degrees (0 = +x, the aortic side).
    height : distance from the cavity centre to the rim's mean plane along the axis, mm.
    rim_angle : interior dihedral angle between the cap (the rim's plane) and the wall along the
        rim, degrees: 90 for a straight tube, less for a lip that flares out towards the rim
        (the cavity is then a wedge of that angle under the cap).
    lip : axial height of the straight strip of wall below the rim that meets the cap at
        ``rim_angle``, mm.
    bend : axial height of the curved strip that turns the lip into the straight tube, mm.
    saddle : amplitude of the rim height around the axis, ``saddle cos 2(φ - saddle_phase)``,
        mm (0: a planar rim).
    saddle_phase : degrees, measured from ``long axis x orifice axis``.
    offset : distance of the axis from the cavity centre, towards ``azimuth``, mm; less than
        the tube's radius (the tube contains the centre).
    mesh_size : edge length of the mesh along the rim, mm.
    """

    radius: float
    tilt: float
    azimuth: float
    height: float
    rim_angle: float = 90.0
    lip: float = 2.5
    bend: float = 4.0
    saddle: float = 0.0
    saddle_phase: float = 0.0
    offset: float = 0.0
    mesh_size: float = 2.4

    @property
    def flare(self) -> float:
        """How far the rim lies outside the straight tube below the lip, mm."""
        if self.rim_angle >= 90.0:
            return 0.0
        return (self.lip + 0.5 * self.bend) / math.tan(math.radians(self.rim_angle))

    @property
    def axis(self) -> np.ndarray:
        """(3,) float64: unit axis pointing out of the cavity, heart frame."""
        t, a = math.radians(self.tilt), math.radians(self.azimuth)
        return np.array([math.sin(t) * math.cos(a), math.sin(t) * math.sin(a), math.cos(t)])


@dataclass(frozen=True)
class PhantomParams:
    """Shape, mesh and motion of the phantom; lengths in mm, angles in degrees.

    The defaults give an adult LV: end-diastolic volume ~129 mL, ejection fraction ~58 % with
    end-systole at frame 12 of 34, ~88 mm from the apex to the mitral plane, orifices 27 mm
    (mitral) and 21.5 mm (aortic) across with rims ~3.5 mm apart, rim angles 73-92 degrees.

    Attributes
    ----------
    cavity_radii : (x, y) semi-axes of the widest section of the LV body (heart frame).
    equator : z of that section (the cavity centre is the origin).
    apex_depth, base_height : from the widest section down to the apex and up to the top of
        the body.
    apex_shape : superellipse exponent of the apical half: 2 is an ellipsoid, 1 a cone.
    mitral, aortic : the orifices.
    ridge_depth : depth of the ridge between the orifices below the lower of the two rims
        where they are near each other.
    ridge_blend, junction_blend : fillet sizes where the orifice tubes meet each other and the
        ridge, and where they meet the body.
    wall_size, size_grading : edge length of the LV endocardium away from the orifices, and the
        distance over which it shrinks to the rims' ``mesh_size``.
    wall_thickness, apex_thickness : LV wall at end-diastole (epicardium minus endocardium).
    part_size : edge length of the other parts.
    n_frames, end_systole : frames per cycle and the frame of end-systole.
    shortening : fraction of the apex-to-base distance by which the base descends at
        end-systole (the apex stays).
    radial_base, radial_mid, radial_apex : endocardial radial contraction at end-systole (a
        fraction of the distance to the long axis) at the mitral plane, mid-ventricle and apex.
    twist_base, twist_apex : rotation of base and apex about the long axis at end-systole.
    epicardial_ratio : epicardial radial contraction as a fraction of the endocardial one.
    placement_angles : rotations about x, y, z (applied in that order) from the heart frame to
        the file's coordinates; ``placement_origin`` is where the cavity centre goes, mm.
    """

    cavity_radii: tuple[float, float] = (28.0, 26.0)
    equator: float = -4.0
    apex_depth: float = 46.0
    base_height: float = 30.0
    apex_shape: float = 2.0
    mitral: Orifice = Orifice(
        radius=13.5, tilt=4.0, azimuth=180.0, height=38.0, rim_angle=82.0, saddle=1.5,
        saddle_phase=90.0, offset=3.0, mesh_size=2.6,
    )  # fmt: skip
    aortic: Orifice = Orifice(
        radius=10.75, tilt=24.0, azimuth=0.0, height=38.0, rim_angle=84.0, saddle=0.6,
        offset=4.0, mesh_size=2.2,
    )  # fmt: skip
    ridge_depth: float = 3.0
    ridge_blend: float = 1.5
    junction_blend: float = 8.0
    wall_size: float = 4.6
    size_grading: float = 14.0
    wall_thickness: float = 9.0
    apex_thickness: float = 7.0
    part_size: float = 8.0
    n_frames: int = 34
    end_systole: int = 12
    shortening: float = 0.12
    radial_base: float = 0.08
    radial_mid: float = 0.28
    radial_apex: float = 0.7
    twist_base: float = -4.0
    twist_apex: float = 10.0
    epicardial_ratio: float = 0.35
    placement_angles: tuple[float, float, float] = (30.0, -40.0, 25.0)
    placement_origin: tuple[float, float, float] = (120.0, 110.0, 95.0)


# ---------------------------------------------------------------------------------------------
# Small vectorised helpers


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def _step(x: np.ndarray) -> np.ndarray:
    """C² smoothstep: 0 below 0, 1 above 1 (steepest slope 15/8 at 1/2)."""
    x = np.clip(x, 0.0, 1.0)
    return x * x * x * (x * (x * 6.0 - 15.0) + 10.0)


def _smooth_max(a: np.ndarray, b: np.ndarray, k) -> np.ndarray:
    """C¹ maximum: equal to ``max(a, b)`` where ``|a - b| >= k``, rounded within ``k``.

    ``k`` (> 0) is a number or an array as large as ``a`` that varies smoothly.
    """
    h = np.maximum(1.0 - np.abs(a - b) / k, 0.0)
    return np.maximum(a, b) + 0.25 * k * h * h


def _smooth_min(a: np.ndarray, b: np.ndarray, k: float) -> np.ndarray:
    return -_smooth_max(-a, -b, k)


def _bisect(inside: Callable[[np.ndarray], np.ndarray], lo: np.ndarray, hi: np.ndarray, n=36):
    """The boundary of ``inside`` between ``lo`` (inside) and ``hi`` (outside), elementwise."""
    for _ in range(n):
        mid = 0.5 * (lo + hi)
        ok = inside(mid)
        lo, hi = np.where(ok, mid, lo), np.where(ok, hi, mid)
    return 0.5 * (lo + hi)


def _rotation(angles_deg) -> np.ndarray:
    """(3, 3) rotation: about x, then y, then z by ``angles_deg``."""
    ax, ay, az = np.radians(angles_deg)
    rx = np.array([[1, 0, 0], [0, math.cos(ax), -math.sin(ax)], [0, math.sin(ax), math.cos(ax)]])
    ry = np.array([[math.cos(ay), 0, math.sin(ay)], [0, 1, 0], [-math.sin(ay), 0, math.cos(ay)]])
    rz = np.array([[math.cos(az), -math.sin(az), 0], [math.sin(az), math.cos(az), 0], [0, 0, 1]])
    return rz @ ry @ rx


def _fibonacci(n: int) -> np.ndarray:
    """(n, 3) nearly uniform unit vectors (a Fibonacci lattice)."""
    i = np.arange(n) + 0.5
    z = 1.0 - 2.0 * i / n
    phi = math.pi * (1.0 + math.sqrt(5.0)) * i
    r = np.sqrt(1.0 - z * z)
    return np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=1)


# ---------------------------------------------------------------------------------------------
# Solids: signed-distance estimates (mm, negative inside)


@dataclass(frozen=True)
class _Body:
    """Convex solid ``hypot(x / ax, y / ay) <= f(z)`` with elliptic sections (heart frame, mm).

    ``f`` is 1 at ``z0`` and falls to 0 at ``z0 + top`` along an ellipse and at ``z0 - bottom``
    along a superellipse of exponent ``shape`` (2 round, towards 1 pointed).
    """

    ax: float
    ay: float
    z0: float
    top: float
    bottom: float
    shape: float = 2.0

    def profile(self, z: np.ndarray) -> np.ndarray:
        """(n,) the section's scale ``f(z)`` (0 beyond the ends)."""
        up = z >= self.z0
        u = np.clip(np.where(up, (z - self.z0) / self.top, (self.z0 - z) / self.bottom), 0, 1)
        n = np.where(up, 2.0, self.shape)
        return (1.0 - u**n) ** (1.0 / n)

    def level(self, x: np.ndarray) -> np.ndarray:
        """``L / |grad L|`` for ``L = hypot(x/ax, y/ay)² - F(z)``, ``F = f²`` continued past
        the ends with the opposite sign (a first-order distance estimate)."""
        dz = x[..., 2] - self.z0
        up = dz >= 0
        b = np.where(up, self.top, self.bottom)
        u = np.abs(dz) / b
        if self.shape == 2.0:
            big_f, dfdz = 1.0 - u * u, -2.0 * dz / (b * b)
        else:
            n = np.where(up, 2.0, self.shape)
            g = 1.0 - u**n
            big_f = np.sign(g) * np.abs(g) ** (2.0 / n)
            dfdz = -2.0 * u ** (n - 1.0) * np.abs(g) ** (2.0 / n - 1.0) * np.sign(dz) / b
        gx, gy = x[..., 0] / self.ax**2, x[..., 1] / self.ay**2
        big_l = x[..., 0] * gx + x[..., 1] * gy - big_f
        grad = np.sqrt(4.0 * (gx * gx + gy * gy) + dfdz * dfdz)
        return big_l / np.maximum(grad, 1e-9)


@dataclass(frozen=True)
class _Ellipsoid:
    centre: np.ndarray
    axes: np.ndarray  # (3, 3) rows: unit axes
    semi: np.ndarray  # (3,) semi-axes, mm

    def level(self, x: np.ndarray) -> np.ndarray:
        q = ((x - self.centre) @ self.axes.T) / self.semi
        grad = 2.0 * np.linalg.norm(q / self.semi, axis=-1)
        return ((q * q).sum(axis=-1) - 1.0) / np.maximum(grad, 1e-9)


@dataclass(frozen=True)
class _Tube:
    """An orifice: a half-infinite cylinder (axis ``offset`` from the cavity centre), cut at a
    saddle-shaped rim, and the push that flares its top into a lip (see :class:`Orifice`).

    Heights ``ζ`` are measured along the axis from the plane through the cavity centre.
    """

    origin: np.ndarray
    axis: np.ndarray
    e1: np.ndarray
    e2: np.ndarray
    throat: float
    height: float
    saddle: float
    phase: float
    flare: float
    lip: float
    bend: float
    slope: float
    size: float

    @classmethod
    def of(cls, o: Orifice) -> _Tube:
        a = o.axis
        e1 = _unit(np.cross([0.0, 0.0, 1.0], a)) if o.tilt > 0 else np.array([0.0, 1.0, 0.0])
        e2 = np.cross(a, e1)
        slope = 0.0 if o.rim_angle >= 90 else 1.0 / math.tan(math.radians(o.rim_angle))
        throat = o.radius - o.flare
        if not throat > 0 or not 0 <= o.offset < throat:
            raise ParameterError(
                f"orifice radius = {o.radius} mm, offset = {o.offset} mm, flare = {o.flare:.3g} "
                "mm: expected 0 <= offset < radius - flare (the tube must contain the centre)"
            )
        return cls(
            -o.offset * e2, a, e1, e2, throat, o.height, o.saddle, math.radians(o.saddle_phase),
            o.flare, o.lip, o.bend, slope, o.mesh_size,
        )  # fmt: skip

    def rim_height(self, phi: np.ndarray) -> np.ndarray:
        return self.height + self.saddle * np.cos(2.0 * (phi - self.phase))

    def local(self, x: np.ndarray):
        """Height ``ζ``, offset from the axis ``q``, its length ``ρ`` and azimuth ``φ``."""
        y = x - self.origin
        zeta = y @ self.axis
        q = y - zeta[..., None] * self.axis
        return zeta, q, np.linalg.norm(q, axis=-1), np.arctan2(q @ self.e2, q @ self.e1)

    def level(self, x: np.ndarray) -> np.ndarray:
        y = x - self.origin
        zeta = y @ self.axis
        rho = np.sqrt(np.maximum(np.einsum("...i,...i->...", y, y) - zeta * zeta, 0.0))
        return np.maximum(rho - self.throat, -zeta - 10.0)

    def above_rim(self, x: np.ndarray) -> np.ndarray:
        """(n,) bool: points on the tube's wall above the rim, i.e. in the hole (the level set
        there is the wall itself; the other tube's wall is at least a gap away)."""
        zeta, _, rho, phi = self.local(x)
        return (zeta > self.rim_height(phi) + 1e-9) & (rho < self.throat + _WALL_BAND)

    def rim(self, s: np.ndarray) -> np.ndarray:
        """(m, 3) rim points (before the flare) at parameters ``s`` in [0, 1)."""
        phi = 2.0 * math.pi * s
        return (
            self.origin
            + self.rim_height(phi)[:, None] * self.axis
            + self.throat * (np.cos(phi)[:, None] * self.e1 + np.sin(phi)[:, None] * self.e2)
        )

    def _push(self, depth: np.ndarray) -> np.ndarray:
        """Outward push of the wall at ``depth`` below the rim (mm): the lip's profile."""
        tail = 0.5 * self.bend * self.slope
        straight = self.flare - self.slope * depth
        curved = tail * (1.0 - (depth - self.lip) / self.bend) ** 2
        return np.where(
            depth <= 0, self.flare, np.where(depth <= self.lip, straight, np.where(
                depth <= self.lip + self.bend, curved, 0.0))
        )  # fmt: skip

    def _cutoff(self, rho: np.ndarray) -> np.ndarray:
        # 1 around the tube wall; the outer ramp is long enough (slope <= 0.75 / flare) that
        # rho + push * cutoff stays increasing in rho: the push is a diffeomorphism.
        outer = max(2.5 * self.flare, 3.0)
        return _step((rho - self.throat + 4.0) / 3.5) * (
            1.0 - _step((rho - self.throat - 0.5) / outer)
        )

    def warp(self, x: np.ndarray) -> np.ndarray:
        if self.flare == 0:
            return x
        zeta, q, rho, phi = self.local(x)
        push = self._push(self.rim_height(phi) - zeta) * self._cutoff(rho)
        return x + (push / np.maximum(rho, 1e-300))[:, None] * q

    def unwarp(self, x: np.ndarray) -> np.ndarray:
        if self.flare == 0:
            return x
        zeta, q, rho_out, phi = self.local(x)
        push = self._push(self.rim_height(phi) - zeta)
        rho = _bisect(
            lambda r: r + push * self._cutoff(r) < rho_out,
            np.maximum(rho_out - self.flare, 0.0),
            rho_out,
            30,
        )
        return x + (rho / np.maximum(rho_out, 1e-300) - 1.0)[:, None] * q


# ---------------------------------------------------------------------------------------------
# Implicit surface parts


@dataclass(frozen=True, eq=False)
class _Part:
    """A surface part: ``shape({y : level(y) = 0})`` minus its holes (heart frame, mm).

    The mesher works on base-space points ``y`` of the level set; the mesh's points are
    ``shape(y)``. Lengths and angles are measured after ``metric`` (a diffeomorphism, by
    default ``shape``) so that triangles can be shaped for a deformed configuration;
    ``metric_inverse`` undoes it.

    ``centre`` is inside and sees the whole surface along rays (used to triangulate the sphere
    of directions at the start); ``reach`` bounds the part's distance from it. ``size`` is the
    target edge length away from the rims; near rim ``k`` it shrinks to ``rim_sizes[k]`` over
    the distance ``grading``. ``hole(y)`` tells the points of the level set that lie in an
    opening (beyond a rim).
    """

    level: Callable[[np.ndarray], np.ndarray]
    centre: np.ndarray
    reach: float
    size: float
    grading: float = 10.0
    rims: tuple[Callable[[np.ndarray], np.ndarray], ...] = ()
    rim_sizes: tuple[float, ...] = ()
    hole: Callable[[np.ndarray], np.ndarray] | None = None
    shape: Callable[[np.ndarray], np.ndarray] | None = None
    metric: Callable[[np.ndarray], np.ndarray] | None = None
    metric_inverse: Callable[[np.ndarray], np.ndarray] | None = None

    def output(self, y: np.ndarray) -> np.ndarray:
        return y if self.shape is None else self.shape(y)

    def to_metric(self, y: np.ndarray) -> np.ndarray:
        return self.output(y) if self.metric is None else self.metric(y)

    def from_metric(self, x: np.ndarray) -> np.ndarray:
        return x if self.metric_inverse is None else self.metric_inverse(x)

    def _level_and_gradient(self, y: np.ndarray, h: float = 1e-5):
        """The level function and its forward-difference gradient (n, 3)."""
        f = self.level(y)
        g = np.stack([self.level(y + h * e) - f for e in np.eye(3)], axis=1) / h
        return f, g

    def gradient(self, y: np.ndarray) -> np.ndarray:
        return self._level_and_gradient(y)[1]

    def project(self, y: np.ndarray, steps: int = 4) -> np.ndarray:
        """Newton steps along the gradient onto the level set."""
        for _ in range(steps):
            f, g = self._level_and_gradient(y)
            y = y - (f / np.maximum((g * g).sum(axis=1), 1e-12))[:, None] * g
        return y

    def cast(self, w: np.ndarray, step: float = 1.0) -> np.ndarray:
        """(n, 3) first crossing of the level set along the rays ``centre + s w``.

        Marches in steps of ``step`` mm (features thinner than that along a ray can be
        missed), then bisects.
        """
        s = np.arange(0.0, self.reach + step, step)
        j = np.zeros(len(w), dtype=np.int64)
        for i in range(0, len(w), 256):
            d = w[i : i + 256]
            hit = self.level(self.centre + s[None, :, None] * d[:, None, :]) >= 0
            j[i : i + 256] = np.where(hit.any(axis=1), hit.argmax(axis=1), len(s) - 1)
        lo, hi = s[np.maximum(j - 1, 0)], s[j]
        t = _bisect(lambda t: self.level(self.centre + t[:, None] * w) < 0, lo, hi, 24)
        return self.centre + t[:, None] * w

    def in_hole(self, y: np.ndarray) -> np.ndarray:
        return np.zeros(len(y), dtype=bool) if self.hole is None else self.hole(y)

    def facing(self, y: np.ndarray, faces: np.ndarray) -> np.ndarray:
        """(k,) bool: each triangle's normal agrees with the outward normal of the level set
        at its three corners (on the surface, where the gradient is meaningful)."""
        t = y[faces]
        n = np.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0])
        g = self.gradient(t.reshape(-1, 3)).reshape(-1, 3, 3)
        return (np.einsum("ij,ikj->ik", n, g) > 0).all(axis=1)


class _Sizing:
    """Target edge length at points: the part's ``size``, graded (over ``grading``) down to
    the sizes at the rim vertices ``rim (m, 3)``, ``rim_size (m,)``."""

    def __init__(self, part: _Part, rim: np.ndarray, rim_size: np.ndarray):
        self.size, self.grading = part.size, part.grading
        self.rim_size = rim_size
        self.tree = cKDTree(rim) if len(rim) else None

    def __call__(self, x: np.ndarray) -> np.ndarray:
        h = np.full(len(x), self.size)
        if self.tree is not None:
            # The nearest rim vertices decide (the others are farther and not much smaller).
            d, i = self.tree.query(x, k=min(8, len(self.rim_size)))
            g = np.exp(-((d / self.grading) ** 2))
            h = np.minimum(h, (self.size - (self.size - self.rim_size[i]) * g).min(axis=1))
        return h


# ---------------------------------------------------------------------------------------------
# Surface mesher


@dataclass(frozen=True, eq=False)
class _Mesh:
    """A meshed part at end-diastole: points (heart frame, mm), faces, rim vertex loops."""

    points: np.ndarray
    faces: np.ndarray
    rims: tuple[np.ndarray, ...]


def _rim_points(part: _Part) -> tuple[list[np.ndarray], np.ndarray]:
    """Base-space points of every rim and their target edge lengths (heart frame, mm).

    Points follow each rim at its ``rim_sizes`` spacing, closer where another rim comes near
    (a fraction ``_RIDGE_SIZE`` of the distance between them, so that the narrow ridge between
    two openings gets several rows of triangles).
    """
    s = np.arange(2048) / 2048
    dense = [part.to_metric(rim(s)) for rim in part.rims]
    rims, sizes = [], []
    for k, (rim, x) in enumerate(zip(part.rims, dense, strict=True)):
        h = np.full(len(s), part.rim_sizes[k])
        for j, other in enumerate(dense):
            if j != k:
                d = np.sqrt(((x[:, None, :] - other[None, ::8, :]) ** 2).sum(axis=2).min(axis=1))
                h = np.minimum(h, _RIDGE_SIZE * d + 0.5 * part.rim_sizes[k] * _step(d / 12.0))
        seg = np.linalg.norm(np.roll(x, -1, axis=0) - x, axis=1)
        count = np.concatenate([[0.0], np.cumsum(seg / h)])
        n = max(8, round(count[-1]))
        at = np.interp(np.arange(n) * count[-1] / n, count, np.arange(2049) / 2048)
        rims.append(rim(at))
        sizes.append(np.interp(at, s, h, period=1.0))
    return rims, np.concatenate(sizes) if sizes else np.zeros(0)


def _ridge_seeds(part: _Part, rims: list[np.ndarray], rim_size: np.ndarray) -> np.ndarray:
    """(q, 3) surface points between nearby vertices of different rims (on their ridge)."""
    out = []
    start = np.cumsum([0] + [len(r) for r in rims])
    for k in range(len(rims)):
        for j in range(k + 1, len(rims)):
            xk, xj = part.to_metric(rims[k]), part.to_metric(rims[j])
            d = np.linalg.norm(xk[:, None, :] - xj[None, :, :], axis=2)
            near = np.flatnonzero(d.min(axis=1) < _RIDGE_SEEDS * rim_size[start[k] : start[k + 1]])
            if len(near):
                mate = d[near].argmin(axis=1)
                w = _unit(rims[k][near] - part.centre) + _unit(rims[j][mate] - part.centre)
                out.append(part.cast(_unit(w)))
    return np.concatenate(out) if out else np.zeros((0, 3))


def _interior_quads(faces: np.ndarray):
    """Interior edges as (table, f1, f2, a, b, c, d): ``f1 = (a, b, c)``, ``f2 = (b, a, d)``."""
    table = edge_table(faces)
    pairs = table.partner_pairs()
    pairs = pairs[table.counts[table.half_edge_edge[pairs[:, 0]]] == 2]
    f1, j1 = np.divmod(pairs[:, 0], 3)
    f2, j2 = np.divmod(pairs[:, 1], 3)
    a, b, c = faces[f1, j1], faces[f1, (j1 + 1) % 3], faces[f1, (j1 + 2) % 3]
    d = faces[f2, (j2 + 2) % 3]
    return table, f1, f2, a, b, c, d


def _independent(score: np.ndarray, f1: np.ndarray, f2: np.ndarray, n_faces: int) -> np.ndarray:
    """Indices of candidates (finite ``score``) that beat every candidate sharing a face."""
    cand = np.flatnonzero(np.isfinite(score))
    rank = np.zeros(len(score), dtype=np.int64)
    rank[cand[np.argsort(score[cand], kind="stable")]] = np.arange(1, len(cand) + 1)
    best = np.zeros(n_faces, dtype=np.int64)
    np.maximum.at(best, f1[cand], rank[cand])
    np.maximum.at(best, f2[cand], rank[cand])
    return cand[(best[f1[cand]] == rank[cand]) & (best[f2[cand]] == rank[cand])]


def _midpoints(part: _Part, y: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Surface points between ``y[a]`` and ``y[b]``: the projected chord middle, or where the
    chord crosses outside the part (over a fold) the surface along the middle ray."""
    mid = 0.5 * (y[a] + y[b])
    out = part.project(mid)
    far = np.linalg.norm(out - mid, axis=1) > 0.3 * np.linalg.norm(y[a] - y[b], axis=1)
    if far.any():
        w = _unit(y[a[far]] - part.centre) + _unit(y[b[far]] - part.centre)
        out[far] = part.cast(_unit(w))
    return out


def _angle_at(x: np.ndarray, p: np.ndarray, q: np.ndarray, r: np.ndarray) -> np.ndarray:
    u, v = x[q] - x[p], x[r] - x[p]
    cos = np.einsum("ij,ij->i", u, v) / (np.linalg.norm(u, axis=1) * np.linalg.norm(v, axis=1))
    return np.arccos(np.clip(cos, -1.0, 1.0))


def _halves(a, b, c, d, m) -> list[np.ndarray]:
    """Faces ``(a, b, c)`` and ``(b, a, d)`` split at ``m`` on their edge ``ab``: the halves
    ``(a, m, c)``, ``(m, b, c)``, ``(b, m, d)``, ``(m, a, d)``, each (s, 3)."""
    return [np.stack(t, axis=1) for t in ((a, m, c), (m, b, c), (b, m, d), (m, a, d))]


def _split(part: _Part, size: _Sizing, y: np.ndarray, faces: np.ndarray, radial: bool = False):
    """Split interior edges longer than 4/3 of the target, or far from the surface, in two.

    With ``radial`` the new vertex is where the middle ray from the centre meets the surface
    (the mesh stays a radial graph: it refines the first triangulation of the directions);
    otherwise it is the projected middle of the edge, and a split must not fold a triangle.
    """
    for _ in range(10):
        x = part.to_metric(y)
        _, f1, f2, a, b, c, d = _interior_quads(faces)
        length = np.linalg.norm(x[a] - x[b], axis=1)
        h = size(0.5 * (x[a] + x[b]))
        long = length > 4.0 / 3.0 * h
        # Only the candidates' middles are computed (they cost a projection each).
        maybe = np.flatnonzero(long | (length > 0.6 * h))
        if radial:
            ym = part.cast(
                _unit(_unit(y[a[maybe]] - part.centre) + _unit(y[b[maybe]] - part.centre))
            )
        else:
            ym = _midpoints(part, y, a[maybe], b[maybe])
        off = np.linalg.norm(part.to_metric(ym) - 0.5 * (x[a[maybe]] + x[b[maybe]]), axis=1)
        want = np.zeros(len(a), dtype=bool)
        want[maybe] = long[maybe] | ((off > 0.15 * length[maybe]) & radial)
        score = np.full(len(a), -np.inf)
        score[want] = (length / h)[want]
        sel = _independent(score, f1, f2, len(faces))
        if not len(sel):
            break
        mid = np.zeros((len(a), 3))
        mid[maybe] = ym
        if not radial:
            # A split must not fold a triangle that faced outwards, nor leave both halves of
            # one that did not folded (the folds would multiply).
            trial = np.concatenate([y, mid[sel]])
            m = len(y) + np.arange(len(sel))
            good = [part.facing(trial, t) for t in _halves(a[sel], b[sel], c[sel], d[sel], m)]
            was1 = part.facing(y, faces[f1[sel]])
            was2 = part.facing(y, faces[f2[sel]])
            ok1 = np.where(was1, good[0] & good[1], good[0] | good[1])
            ok2 = np.where(was2, good[2] & good[3], good[2] | good[3])
            sel = sel[ok1 & ok2]
            if not len(sel):
                break
        new = _halves(a[sel], b[sel], c[sel], d[sel], len(y) + np.arange(len(sel)))
        y = np.concatenate([y, mid[sel]])
        faces = faces.copy()
        faces[f1[sel]] = new[0]
        faces[f2[sel]] = new[2]
        faces = np.concatenate([faces, new[1], new[3]])
    return y, faces


def _flip(part: _Part, y: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Flip interior edges to the 3-D Delaunay criterion (opposite angles summing below π)."""
    x = part.to_metric(y)
    n = len(y)
    for _ in range(12):
        table, f1, f2, a, b, c, d = _interior_quads(faces)
        excess = _angle_at(x, c, a, b) + _angle_at(x, d, a, b) - math.pi
        n_old = np.cross(x[b] - x[a], x[c] - x[a]) + np.cross(x[a] - x[b], x[d] - x[b])
        n1 = np.cross(x[d] - x[a], x[c] - x[a])
        n2 = np.cross(x[b] - x[d], x[c] - x[d])
        valence = np.bincount(table.edges.ravel(), minlength=n)
        existing = np.isin(np.minimum(c, d) * n + np.maximum(c, d), table.edges @ [n, 1])
        # A flip that unfolds a triangle is taken even against the Delaunay criterion.
        facing = part.facing(y, faces)
        unfold = ~facing[f1] | ~facing[f2]
        ok = (
            ((excess > 1e-9) | unfold)
            & (valence[a] > 3)
            & (valence[b] > 3)
            & ~existing
            & (np.einsum("ij,ij->i", n1, n_old) > 0)
            & (np.einsum("ij,ij->i", n2, n_old) > 0)
            & (np.einsum("ij,ij->i", n1, n2) > 0)
        )
        cand = np.flatnonzero(ok)
        # The new edge must lie on the surface (not bridge a fold) and face outwards.
        ym = part.project(0.5 * (y[c[cand]] + y[d[cand]]))
        near = np.linalg.norm(part.to_metric(ym) - 0.5 * (x[c[cand]] + x[d[cand]]), axis=1)
        good = near < 0.1 * np.linalg.norm(x[c[cand]] - x[d[cand]], axis=1)
        good &= part.facing(y, np.stack([a[cand], d[cand], c[cand]], axis=1))
        good &= part.facing(y, np.stack([d[cand], b[cand], c[cand]], axis=1))
        ok[cand[~good]] = False
        sel = _independent(np.where(ok, excess + 10.0 * unfold, -np.inf), f1, f2, len(faces))
        # Two flips must neither create the same edge nor take a vertex below valence 3.
        key = np.minimum(c[sel], d[sel]) * n + np.maximum(c[sel], d[sel])
        sel = sel[np.sort(np.unique(key, return_index=True)[1])]
        lost = np.bincount(np.concatenate([a[sel], b[sel]]), minlength=n)
        sel = sel[(valence[a[sel]] - lost[a[sel]] >= 3) & (valence[b[sel]] - lost[b[sel]] >= 3)]
        if not len(sel):
            break
        faces = faces.copy()
        faces[f1[sel]] = np.stack([a[sel], d[sel], c[sel]], axis=1)
        faces[f2[sel]] = np.stack([d[sel], b[sel], c[sel]], axis=1)
    return faces


def _smooth(part: _Part, size: _Sizing, y, faces, fixed, relax=0.5) -> np.ndarray:
    """Move free vertices tangentially towards the size-weighted centroid of their triangles."""
    x = part.to_metric(y)
    n = len(y)
    tri = x[faces]
    centre = tri.mean(axis=1)
    cross = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    weight = 0.5 * np.linalg.norm(cross, axis=1) / size(centre) ** 2
    idx = faces.ravel()

    def gather(values):
        return np.stack(
            [np.bincount(idx, weights=np.repeat(values[:, k], 3), minlength=n) for k in range(3)],
            axis=1,
        )

    wsum = np.bincount(idx, weights=np.repeat(weight, 3), minlength=n)
    target = gather(weight[:, None] * centre) / wsum[:, None]
    normal = _unit(gather(cross))
    step = target - x
    step -= np.einsum("ij,ij->i", step, normal)[:, None] * normal
    new = part.project(part.from_metric(x + relax * step))
    new[fixed] = y[fixed]
    # Keep the triangles that faced outwards facing outwards, and the vertices out of the
    # openings (folded triangles may move: that is how they unfold).
    was = part.facing(y, faces)
    for _ in range(6):
        back = np.zeros(n, dtype=bool)
        back[faces[was & ~part.facing(new, faces)].ravel()] = True
        back |= part.in_hole(new) & ~fixed
        if not back.any():
            break
        new[back] = y[back]
    return new


def _mesh_part(part: _Part, n_seed: int = 96, rounds: int = 12) -> _Mesh:
    """Mesh a part (see the module docstring); raises :class:`ParameterError` if invalid."""
    rims, rim_size = _rim_points(part)
    rim_x = part.to_metric(np.concatenate(rims)) if rims else np.zeros((0, 3))
    seeds = _fibonacci(n_seed)
    ys = part.cast(seeds)
    xs = part.to_metric(ys)
    keep = ~part.in_hole(ys)
    if rims:
        d2 = ((xs[:, None, :] - rim_x[None, :, :]) ** 2).sum(axis=2).min(axis=1)
        keep &= d2 > (2.0 * max(part.rim_sizes)) ** 2
    # Seeds on the ridges between openings, so that no first triangle bridges a ridge.
    ridge = _ridge_seeds(part, rims, rim_size)
    y = np.concatenate([*rims, ridge, ys[keep]])
    w = _unit(y - part.centre)
    n_rim = sum(len(r) for r in rims)
    faces = ConvexHull(w).simplices.astype(np.int64)
    t = w[faces]
    outward = np.einsum("ij,ij->i", t[:, 0], np.cross(t[:, 1], t[:, 2])) > 0
    faces = np.where(outward[:, None], faces, faces[:, ::-1])
    start, loops = 0, []
    for r in rims:
        on = ((faces >= start) & (faces < start + len(r))).all(axis=1)
        inside = part.in_hole(part.cast(_unit(w[faces].sum(axis=1))))
        faces = faces[~(on & inside)]
        loops.append(np.arange(start, start + len(r)))
        start += len(r)
    size = _Sizing(part, rim_x, rim_size)
    fixed = np.arange(len(y)) < n_rim
    for i in range(rounds):
        # The first splits refine the triangulation of the directions, along rays.
        y, faces = _split(part, size, y, faces, radial=i == 0)
        fixed = np.arange(len(y)) < n_rim
        faces = _flip(part, y, faces)
        y = _smooth(part, size, y, faces, fixed)
        faces = _flip(part, y, faces)
    for _ in range(6):
        y = _smooth(part, size, y, faces, fixed)
        faces = _flip(part, y, faces)
    mesh = _Mesh(part.output(y), faces, tuple(loops))
    _check_mesh(part, y, mesh)
    return mesh


def _check_mesh(part: _Part, y: np.ndarray, mesh: _Mesh) -> None:
    """Raise :class:`ParameterError` unless the mesh is a manifold open exactly at its rims."""
    table = edge_table(mesh.faces)
    cycles = boundary_cycles(mesh.faces, table)
    want = sorted(tuple(sorted(loop.tolist())) for loop in mesh.rims)
    got = sorted(tuple(sorted(c.tolist())) for c in cycles)
    if table.counts.max() > 2 or want != got:
        raise ParameterError(
            "the phantom parameters give an invalid mesh "
            f"({len(cycles)} boundary loops for {len(mesh.rims)} openings)"
        )
    if not part.facing(y, mesh.faces).all():
        raise ParameterError("the phantom parameters give a folded mesh")


# ---------------------------------------------------------------------------------------------
# The parts at end-diastole (heart frame)

#: Gaps (mm) between the LV cavity and the parts above its orifices, and outside the
#: epicardium.
_ATRIUM_GAP = 1.5
_AORTA_GAP = 1.5
_RV_GAP = 2.0
#: Points of the level set this close to an orifice tube's wall (mm) above its rim are in
#: the opening.
_WALL_BAND = 0.25
#: Contraction state in which the LV endocardium's triangles are shaped.
_MESH_STATE = 0.7
#: Edge length along a rim, as a fraction of the distance to another rim (the ridge).
_RIDGE_SIZE = 0.3
#: Rim vertices closer to another rim than this many of their edge lengths get a seed
#: between them (on the ridge) in the first triangulation.
_RIDGE_SEEDS = 5.0
#: Blend width of the filling between the orifice tubes under the ridge, relative to the
#: distance between them at the rims.
_RIDGE_FILL = 2.5


def _lv_body(p: PhantomParams) -> _Body:
    rx, ry = p.cavity_radii
    return _Body(rx, ry, p.equator, p.base_height, p.apex_depth, p.apex_shape)


def _epi_body(p: PhantomParams, extra: float = 0.0) -> _Body:
    rx, ry = p.cavity_radii
    t = p.wall_thickness + extra
    # A tall top keeps the epicardium wide at the base, where the orifice tubes pass.
    return _Body(
        rx + t, ry + t, p.equator, p.base_height + 30.0 + extra,
        p.apex_depth + p.apex_thickness + extra, p.apex_shape,
    )  # fmt: skip


def _endocardium(p: PhantomParams) -> tuple[_Part, tuple[_Tube, _Tube]]:
    body = _lv_body(p)
    mitral, aortic = tubes = (_Tube.of(p.mitral), _Tube.of(p.aortic))
    # The ridge between the orifices is a narrow strip below the rims, not a deep cleft: the
    # gap between the tubes is filled up to ``ridge_depth`` below the lowest point of either
    # rim near the other tube. The filling is a smooth union of the tubes ``wide`` enough to
    # bridge the gap, raised by ``ridge_blend`` where the tubes are far apart so that it adds
    # to the union only in the gap.
    ring = np.arange(720) / 720
    gap = min(float(o.level(t.rim(ring)).min()) for t, o in ((mitral, aortic), (aortic, mitral)))
    wide = _RIDGE_FILL * max(gap, 1.0)
    floors = []
    for t, other in ((mitral, aortic), (aortic, mitral)):
        rim = t.rim(ring)
        near = other.level(rim) < wide
        floors.append((t.axis, float((rim[near] @ t.axis).min()) - p.ridge_depth))
    k = p.ridge_blend

    def level(y):
        a, b = mitral.level(y), aortic.level(y)
        apart = np.minimum(np.abs(a - b) / wide, 1.0)
        fill = _smooth_min(a, b, wide) + k * apart * apart
        for axis, floor in floors:
            fill = _smooth_max(fill, y @ axis - floor, k)
        t = _smooth_min(_smooth_min(a, b, k), fill, k)
        return _smooth_min(body.level(y), t, p.junction_blend)

    def hole(y):
        return mitral.above_rim(y) | aortic.above_rim(y)

    def shape(y):
        return aortic.warp(mitral.warp(y))

    # Triangles are shaped in a systolic configuration, so that they stay good both at
    # end-diastole and at end-systole (the motion is far from conformal near the apex).
    def metric(y):
        return _lv_motion(shape(y), _MESH_STATE, p)

    def metric_inverse(x):
        return mitral.unwarp(aortic.unwarp(_lv_motion_inverse(x, _MESH_STATE, p)))

    for name, tube in zip(("mitral", "aortic"), tubes, strict=True):
        off = float(np.abs(level(tube.rim(np.arange(256) / 256))).max())
        if off > 1e-9:
            raise ParameterError(
                f"the {name} rim is not on the {name} tube (the body or the other orifice "
                f"comes within the blend there, {off:.3g} mm): move the orifices apart or "
                "lower the body"
            )
    part = _Part(
        level, np.zeros(3), 1.2 * (p.apex_depth - p.equator + max(p.cavity_radii)),
        p.wall_size, p.size_grading, (mitral.rim, aortic.rim), (mitral.size, aortic.size),
        hole, shape, metric, metric_inverse,
    )  # fmt: skip
    return part, tubes


def _epicardium(p: PhantomParams) -> _Part:
    body = _epi_body(p)
    cut = p.equator + p.base_height - 2.0
    f = float(body.profile(np.array(cut)))

    def rim(s):
        phi = 2.0 * math.pi * s
        return np.stack(
            [body.ax * f * np.cos(phi), body.ay * f * np.sin(phi), np.full_like(phi, cut)], axis=1
        )

    def hole(y):
        return y[:, 2] > cut + 1e-9

    reach = 2.0 * (body.top + body.bottom + body.ax)
    return _Part(body.level, np.zeros(3), reach, p.part_size, 2.0 * p.part_size, (rim,),
                 (p.part_size,), hole)  # fmt: skip


def _left_atrium(p: PhantomParams, mitral: _Tube) -> tuple[_Part, np.ndarray]:
    """A blob above the mitral orifice whose flat floor clears the rim by ``_ATRIUM_GAP``.

    Returns the part and the centre of its floor (heart frame).
    """
    a = mitral.axis
    floor = mitral.origin + a * (mitral.height + abs(mitral.saddle) + _ATRIUM_GAP)
    centre = floor + 15.0 * a - 8.0 * mitral.e2 - 3.0 * mitral.e1
    blob = _Ellipsoid(centre, np.stack([mitral.e2, mitral.e1, a]), np.array([21.0, 22.0, 26.0]))
    height = float(floor @ a)

    def level(y):
        return _smooth_max(blob.level(y), height - y @ a, 5.0)

    return _Part(level, centre, 80.0, p.part_size), floor


def _right_atrium(p: PhantomParams) -> tuple[_Part, np.ndarray]:
    """An ellipsoid above the right ventricle; returns the part and its lowest point."""
    az = math.radians(-112.0)
    radial = np.array([math.cos(az), math.sin(az), 0.0])
    centre = 52.0 * radial + np.array([0.0, 0.0, 46.0])
    axes = np.stack([radial, np.cross([0.0, 0.0, 1.0], radial), [0.0, 0.0, 1.0]])
    blob = _Ellipsoid(centre, axes, np.array([19.0, 21.0, 23.0]))
    return _Part(blob.level, centre, 80.0, p.part_size), centre - [0.0, 0.0, 23.0]


def _right_ventricle(p: PhantomParams) -> _Part:
    """An ellipsoid beside the septum minus the epicardial solid grown by ``_RV_GAP``."""
    az = math.radians(-55.0)
    radial = np.array([math.cos(az), math.sin(az), 0.0])
    reach = max(p.cavity_radii) + p.wall_thickness
    centre = (reach + 11.0) * radial + np.array([0.0, 0.0, p.equator - 6.0])
    axes = np.stack([radial, np.cross([0.0, 0.0, 1.0], radial), [0.0, 0.0, 1.0]])
    blob = _Ellipsoid(centre, axes, np.array([15.0, 33.0, 36.0]))
    shell = _epi_body(p, _RV_GAP)

    def level(y):
        return _smooth_max(blob.level(y), -shell.level(y), 4.0)

    return _Part(level, centre, 100.0, p.part_size)


def _aorta(p: PhantomParams, aortic: _Tube):
    """Swept tube from just above the aortic rim: a straight root, then an arch.

    Returns points (n, 3), faces (k, 3) and each point's centre-line point (n, 3).
    """
    a = aortic.axis
    start = aortic.origin + a * (aortic.height + abs(aortic.saddle) + _AORTA_GAP)
    side = np.array([-1.0, 0.6, 0.0])
    turn = _unit(side - (side @ a) * a)
    binormal = np.cross(a, turn)
    straight, bend, sweep = 44.0, 20.0, math.radians(160.0)
    length = straight + bend * sweep
    n_around = 16
    spacing = 0.5 * math.sqrt(3.0) * 2.0 * math.pi * 13.0 / n_around
    n_rings = round(length / spacing) + 1
    sigma = np.linspace(0.0, length, n_rings)
    theta = np.clip((sigma - straight) / bend, 0.0, None)
    along = np.minimum(sigma, straight)
    centre = (
        start
        + along[:, None] * a
        + bend * (np.sin(theta)[:, None] * a + (1.0 - np.cos(theta))[:, None] * turn)
    )
    tangent = np.cos(theta)[:, None] * a + np.sin(theta)[:, None] * turn
    normal = np.cross(tangent, binormal)
    # The root bulges (the sinuses), the arch narrows.
    radius = 12.0 + 1.8 * np.exp(-(((sigma - 10.0) / 9.0) ** 2)) - _step(sigma / length)
    ring_no = np.arange(n_rings)[:, None]
    phi = 2.0 * math.pi * (np.arange(n_around)[None, :] + 0.5 * (ring_no % 2)) / n_around
    ring = np.cos(phi)[..., None] * binormal + np.sin(phi)[..., None] * normal[:, None, :]
    points = (centre[:, None, :] + radius[:, None, None] * ring).reshape(-1, 3)
    # Odd rings are turned half a step: their vertex j lies between j and j+1 of the ring below.
    i = np.arange(n_rings - 1)[:, None]
    j = np.arange(n_around)[None, :]
    lo, lo1 = i * n_around + j, i * n_around + (j + 1) % n_around
    up, up1 = lo + n_around, lo1 + n_around
    even = ((i % 2 == 0) & np.ones_like(j, dtype=bool))[..., None]
    t1 = np.where(even, np.stack([lo, lo1, up], -1), np.stack([lo, lo1, up1], -1))
    t2 = np.where(even, np.stack([lo1, up1, up], -1), np.stack([lo, up1, up], -1))
    faces = np.concatenate([t1.reshape(-1, 3), t2.reshape(-1, 3)])
    centres = np.repeat(centre, n_around, axis=0)
    tri = points[faces]
    cross = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    if np.einsum("ij,ij->i", cross, tri.mean(axis=1) - centres[faces[:, 0]]).mean() < 0:
        faces = faces[:, ::-1]
    return points, faces, centres


# ---------------------------------------------------------------------------------------------
# The meshed heart at end-diastole


@dataclass(frozen=True, eq=False)
class _Heart:
    """Every part meshed at end-diastole (heart frame, mm) and what the motion needs."""

    points: dict[str, np.ndarray]
    faces: dict[str, np.ndarray]
    aorta_centres: np.ndarray
    mitral_centre: np.ndarray
    aortic_centre: np.ndarray
    la_floor: np.ndarray
    ra_floor: np.ndarray
    mitral_axis: np.ndarray


@functools.lru_cache(maxsize=8)
def _heart(p: PhantomParams) -> _Heart:
    _check_params(p)
    endo, (mitral, aortic) = _endocardium(p)
    la, la_floor = _left_atrium(p, mitral)
    ra, ra_floor = _right_atrium(p)
    meshes = {
        "lv_epicardium": _mesh_part(_epicardium(p), n_seed=48, rounds=4),
        "left_atrium": _mesh_part(la, n_seed=48, rounds=4),
        "lv_endocardium": _mesh_part(endo),
        "right_atrium": _mesh_part(ra, n_seed=48, rounds=4),
        "right_ventricle": _mesh_part(_right_ventricle(p), n_seed=48, rounds=4),
    }
    points = {k: m.points for k, m in meshes.items()}
    faces = {k: m.faces for k, m in meshes.items()}
    points["aorta"], faces["aorta"], centres = _aorta(p, aortic)
    rims = meshes["lv_endocardium"].rims
    endo_points = points["lv_endocardium"]
    for name, m in meshes.items():
        tri = m.points[m.faces]
        log.debug("phantom %s: %d vertices, %d faces, min angle %.1f deg", name,
                  len(m.points), len(m.faces), triangle_angles(tri).min())  # fmt: skip
    return _Heart(
        points, faces, centres, endo_points[rims[0]].mean(axis=0),
        endo_points[rims[1]].mean(axis=0), la_floor, ra_floor, mitral.axis,
    )  # fmt: skip


def _check_params(p: PhantomParams) -> None:
    if p.n_frames < 4 or not 0 < p.end_systole < p.n_frames - 2:
        raise ParameterError(
            f"n_frames = {p.n_frames}, end_systole = {p.end_systole}: expected n_frames >= 4 "
            "and 0 < end_systole < n_frames - 2"
        )
    # The motion is a diffeomorphism only while sections keep a positive size and heights
    # their order (the descent's slope is at most 2 s shortening); the wall only thickens
    # while the epicardium contracts less than the endocardium.
    limits = {
        "radial_base": 0.9, "radial_mid": 0.9, "radial_apex": 0.9, "shortening": 0.45,
        "epicardial_ratio": 1.0,
    }  # fmt: skip
    for name, top in limits.items():
        value = getattr(p, name)
        if not 0 <= value <= top:
            raise ParameterError(f"{name} = {value}: expected a fraction in [0, {top}]")


# ---------------------------------------------------------------------------------------------
# Motion


def contraction(t: float, params: PhantomParams | None = None) -> float:
    """The contraction state at frame ``t`` (periodic): 0 at end-diastole, 1 at end-systole.

    Ejection is a half cosine from ``t = 0`` to ``end_systole``; diastole is rapid filling
    (to 0.3 within 30 % of diastole), diastasis (0.3 to 0.2 by 68 %) and the atrial kick
    (back to 0 at the end of the period), each a half cosine.
    """
    p = params or PhantomParams()
    period, es = float(p.n_frames), float(p.end_systole)
    t = float(t) % period
    knots = [(0.0, 0.0), (es, 1.0)]
    knots += [(es + f * (period - es), v) for f, v in ((0.3, 0.3), (0.68, 0.2), (1.0, 0.0))]
    for (t0, v0), (t1, v1) in itertools.pairwise(knots):
        if t <= t1:
            return v0 + (v1 - v0) * 0.5 * (1.0 - math.cos(math.pi * (t - t0) / (t1 - t0)))
    return 0.0


def _lv_profile(z: np.ndarray, s: float, p: PhantomParams, ratio: float):
    """At heights ``z`` (heart frame, mm): the radial scale, the twist (radians) and the
    descent (mm) of the LV motion at contraction ``s``."""
    apex = p.equator - p.apex_depth
    base = float(p.mitral.height * math.cos(math.radians(p.mitral.tilt)))
    u = (z - apex) / (base - apex)
    g = (
        p.radial_apex
        + (p.radial_mid - p.radial_apex) * _step(u / 0.5)
        + (p.radial_base - p.radial_mid) * _step((u - 0.5) / 0.5)
    )
    twist = np.radians(s * (p.twist_apex + (p.twist_base - p.twist_apex) * u))
    # The base descends, the apex stays: a descent ~u² (linear above the base, so that heights
    # keep their order: its slope, at most 2 s shortening, stays below 1).
    lift = np.where(u > 1.0, 2.0 * u - 1.0, np.maximum(u, 0.0) ** 2)
    return 1.0 - s * ratio * g, twist, s * p.shortening * (base - apex) * lift


def _lv_motion(x: np.ndarray, s: float, p: PhantomParams, ratio: float = 1.0) -> np.ndarray:
    """The LV's motion at contraction ``s`` (heart frame): the base descends towards the apex,
    sections contract radially by a fraction that grows from base to apex (times ``ratio``)
    and twist.

    Each height is rotated and scaled about the long axis and heights keep their order: the
    map is a diffeomorphism.
    """
    k, twist, descent = _lv_profile(x[:, 2], s, p, ratio)
    c, sn = np.cos(twist), np.sin(twist)
    px, py = k * x[:, 0], k * x[:, 1]
    return np.stack([c * px - sn * py, sn * px + c * py, x[:, 2] - descent], axis=1)


def _lv_motion_inverse(x: np.ndarray, s: float, p: PhantomParams) -> np.ndarray:
    """Inverse of :func:`_lv_motion` (``ratio`` 1)."""
    z = _bisect(lambda z: z - _lv_profile(z, s, p, 1.0)[2] < x[:, 2], x[:, 2], x[:, 2] + 100.0)
    k, twist, _ = _lv_profile(z, s, p, 1.0)
    c, sn = np.cos(twist), np.sin(twist)
    px, py = (c * x[:, 0] + sn * x[:, 1]) / k, (-sn * x[:, 0] + c * x[:, 1]) / k
    return np.stack([px, py, z], axis=1)


def _rv_motion(x: np.ndarray, s: float, p: PhantomParams) -> np.ndarray:
    """The RV's free wall moves towards the septum (radially, keeping the points outside the
    epicardial solid), then everything follows the epicardium."""
    body = _epi_body(p)
    rho = np.hypot(x[:, 0] / body.ax, x[:, 1] / body.ay)
    f = body.profile(x[:, 2])
    squeezed = f + (rho - f) * (1.0 - _RV_SQUEEZE * s)
    scale = np.where(rho > f, squeezed / np.maximum(rho, 1e-12), 1.0)
    y = np.stack([x[:, 0] * scale, x[:, 1] * scale, x[:, 2]], axis=1)
    return _lv_motion(y, s, p, p.epicardial_ratio)


def _follow(x: np.ndarray, anchor: np.ndarray, moved: np.ndarray, axis: np.ndarray,
            stretch: float, widen: float) -> np.ndarray:  # fmt: skip
    """Translate ``x`` with ``anchor -> moved`` and scale it about the anchor by ``stretch``
    along ``axis`` and ``widen`` across it."""
    d = x - anchor
    along = (d @ axis)[:, None] * axis
    return moved + stretch * along + widen * (d - along)


#: Free-wall motion of the right ventricle at end-systole, a fraction of its distance from
#: the epicardium.
_RV_SQUEEZE = 0.3
#: Growth of the atria at end-systole (they fill while the ventricle ejects): along their
#: axis and across it, as fractions; and the aorta's widening.
_LA_FILLING = (0.35, 0.08)
_RA_FILLING = (0.3, 0.08)
_AORTA_WIDENING = 0.05


def _frame_points(h: _Heart, s: float, p: PhantomParams) -> dict[str, np.ndarray]:
    """Every part's points at contraction ``s`` (heart frame, mm)."""
    moved_mitral = _lv_motion(h.mitral_centre[None], s, p)[0]
    moved_aortic = _lv_motion(h.aortic_centre[None], s, p)[0]
    moved_ra = _lv_motion(h.ra_floor[None], s, p, p.epicardial_ratio)[0]
    aorta = h.points["aorta"]
    shift = moved_aortic - h.aortic_centre
    return {
        "lv_epicardium": _lv_motion(h.points["lv_epicardium"], s, p, p.epicardial_ratio),
        "left_atrium": _follow(
            h.points["left_atrium"], h.la_floor, h.la_floor + moved_mitral - h.mitral_centre,
            h.mitral_axis, 1.0 + _LA_FILLING[0] * s, 1.0 + _LA_FILLING[1] * s,
        ),
        "lv_endocardium": _lv_motion(h.points["lv_endocardium"], s, p),
        "right_atrium": _follow(
            h.points["right_atrium"], h.ra_floor, moved_ra, np.array([0.0, 0.0, 1.0]),
            1.0 + _RA_FILLING[0] * s, 1.0 + _RA_FILLING[1] * s,
        ),
        "right_ventricle": _rv_motion(h.points["right_ventricle"], s, p),
        "aorta": (
            h.aorta_centres + shift + (1.0 + _AORTA_WIDENING * s) * (aorta - h.aorta_centres)
        ),
    }  # fmt: skip


# ---------------------------------------------------------------------------------------------
# Public API


def heart_frame(
    t: float, params: PhantomParams | None = None
) -> tuple[Surface, dict[str, tuple[int, int]]]:
    """The whole-heart surface at frame ``t`` of the cycle (any real ``t``; periodic).

    Parameters
    ----------
    t : frame number; 0 is end-diastole, ``params.end_systole`` end-systole.
    params : the phantom; the default one if None.

    Returns
    -------
    surface : Surface
        All parts, in the order of :data:`PARTS`, in millimetres (scanner-like coordinates:
        see ``placement_angles``). ``labels (k,) int32`` is the 1-based part number of each
        face. The vertices and faces are the same for every ``t``; only the points move.
    ranges : dict
        Part name -> ``(first_face, last_face)``, 0-based and inclusive.
    """
    p = params or PhantomParams()
    h = _heart(p)
    moved = _frame_points(h, contraction(t, p), p)
    rot, origin = _rotation(p.placement_angles), np.asarray(p.placement_origin, dtype=float)
    points, faces, labels, ranges = [], [], [], {}
    n_points = n_faces = 0
    for number, name in enumerate(PARTS, start=1):
        f = h.faces[name]
        points.append(moved[name] @ rot.T + origin)
        faces.append(f + n_points)
        labels.append(np.full(len(f), number, dtype=np.int32))
        ranges[name] = (n_faces, n_faces + len(f) - 1)
        n_points += len(moved[name])
        n_faces += len(f)
    surface = Surface(np.concatenate(points), np.concatenate(faces),
                      labels=np.concatenate(labels))  # fmt: skip
    return surface, ranges


def heart_series(
    params: PhantomParams | None = None,
) -> Iterator[tuple[int, Surface, dict[str, tuple[int, int]]]]:
    """Yield ``(t, surface, ranges)`` for the frames ``t = 0 .. n_frames - 1``."""
    p = params or PhantomParams()
    for t in range(p.n_frames):
        surface, ranges = heart_frame(t, p)
        yield t, surface, ranges


def frame_comments(
    t: float,
    ranges: dict[str, tuple[int, int]],
    params: PhantomParams | None = None,
    variant: str | None = None,
) -> list[str]:
    """The header comment lines of a phantom file, in the style of the real CT file's."""
    p = params or PhantomParams()
    s = contraction(t, p)
    phase = {0.0: "end-diastole", 1.0: "end-systole"}.get(round(s, 12), f"contraction {s:.3f}")
    if variant is None:
        lines = [
            f"Synthetic whole-heart phantom (lvstudio.engine.phantom), frame t = {t:g} of the "
            f"cycle t = 0..{p.n_frames - 1} ({phase}); millimetres.",
            f"{len(PARTS)} parts, each a contiguous face-index range; all frames have the same "
            "vertices and faces:",
        ]
    else:
        lines = [
            f"Synthetic whole-heart phantom (lvstudio.engine.phantom), hard variant '{variant}' "
            f"({phase}): {HARD_VARIANT_NOTES[variant]}; millimetres.",
            f"{len(PARTS)} parts, each a contiguous face-index range:",
        ]
    for number, name in enumerate(PARTS, start=1):
        first, last = ranges[name]
        lines.append(
            f"part {number}: faces {first}-{last} (0-based, inclusive): {PART_DESCRIPTIONS[name]}"
        )
    return lines


def frame_path(folder: str | Path, t: int) -> Path:
    """``folder/heart_tNN.off``, zero-padded so that names sort in frame order."""
    return Path(folder) / f"heart_t{t:02d}.off"


def write_series(folder: str | Path, params: PhantomParams | None = None) -> list[Path]:
    """Write every frame of the cycle as ``heart_tNN.off`` into ``folder``; returns the paths."""
    p = params or PhantomParams()
    paths = []
    for t, surface, ranges in heart_series(p):
        path = frame_path(folder, t)
        write_off(path, surface, frame_comments(t, ranges, p), precision=OFF_PRECISION)
        paths.append(path)
    return paths


def _variants() -> dict[str, PhantomParams]:
    p = PhantomParams()
    return {
        # A pointed, narrow apex: the apical half is a superellipse close to a cone.
        "thin_apex": replace(p, apex_shape=1.25, apex_depth=54.0),
        # The aortic rim ~1 mm from the mitral rim, across a shallow sill.
        "close_orifices": replace(
            p, ridge_blend=0.4, ridge_depth=0.5,
            aortic=replace(p.aortic, offset=1.5, height=40.0),
        ),
        # The mitral wall flares into a lip that meets the cap at 20 degrees (the outward
        # normals of wall and cap are 160 degrees apart); the aortic orifice is moved away
        # from the lip.
        "cap160": replace(
            p, mitral=replace(p.mitral, rim_angle=20.0, lip=0.8, bend=1.3, saddle=0.5,
                              mesh_size=1.4, offset=1.0),
            aortic=replace(p.aortic, offset=6.0, height=36.0),
        ),
    }  # fmt: skip


#: Single-frame variants (written at end-diastole) that are hard for feature-aware fitting.
HARD_VARIANTS: dict[str, PhantomParams] = _variants()

#: What each hard variant changes (for the file header).
HARD_VARIANT_NOTES = {
    "thin_apex": "a pointed, narrow apex (apex_shape 1.25, apex_depth 54 mm)",
    "close_orifices": "mitral and aortic rims ~1 mm apart across a shallow sill",
    "cap160": (
        "the mitral wall flares into a lip meeting the cap at ~20 degrees interior angle "
        "(outward normals ~160 degrees apart)"
    ),
}


def write_hard_variants(folder: str | Path) -> list[Path]:
    """Write ``hard_<name>.off`` (end-diastole) for each of :data:`HARD_VARIANTS`."""
    paths = []
    for name, p in HARD_VARIANTS.items():
        surface, ranges = heart_frame(0, p)
        path = Path(folder) / f"hard_{name}.off"
        write_off(path, surface, frame_comments(0, ranges, p, name), precision=OFF_PRECISION)
        paths.append(path)
    return paths
