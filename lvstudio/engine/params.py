"""Fit parameters: a frozen dataclass per stage, defaults, TOML presets, key=value overrides.

Every length is scale-free: it is given in units of the target's length scale ``L`` (the
volume-equivalent diameter of the capped target, ``(6 V / pi)^(1/3)``), so the same defaults
serve a unit ellipsoid, the CT sample (normalised coordinates) and a heart in millimetres.
Parameters resolve in the order defaults → preset (TOML) → ``--set key=value`` overrides; a key is
``stage.name`` (``edge.sigma``) or, where unambiguous, the bare name (``sigma``).

Each field carries metadata used by the CLI, the GUI's parameter panel and the validation:
``help`` (one line), ``unit``, and a range or a set of ``choices``.
"""

from __future__ import annotations

import dataclasses
import tomllib
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any

from .assets import presets
from .errors import ParameterError


def _p(default, help: str, unit: str = "", lo=None, hi=None, choices=None):
    return field(
        default=default,
        metadata={"help": help, "unit": unit, "min": lo, "max": hi, "choices": choices},
    )


@dataclass(frozen=True)
class PlacementParams:
    """Stage 4: scale, centre and orient the template onto the target."""

    method: str = _p(
        "inertia",
        "how the template is placed: on the inertia ellipsoid of the target, or as it is",
        choices=("inertia", "none"),
    )
    scale: float = _p(
        1.0, "template size relative to the volume-equivalent placement", "", 0.2, 5.0
    )


@dataclass(frozen=True)
class DistanceParams:
    """Stage 5: the distance g to the target on the background domain."""

    method: str = _p(
        "exact",
        "exact point-to-triangle distance, or the thesis's FEM Eikonal (slow, approximate)",
        choices=("exact", "eikonal"),
    )
    eikonal_beta: float = _p(
        1.0,
        "Eikonal artificial viscosity beta, in units of the background spacing h",
        "h",
        0.01,
        100.0,
    )


@dataclass(frozen=True)
class EdgeMapParams:
    """Stage 6: the edge map f = exp(-g^2 / (2 sigma^2)) (eq. 2.2)."""

    sigma: float = _p(0.1, "edge-map width sigma", "L", 1e-3, 10.0)
    normalise: bool = _p(
        True, "scale f to peak 1 (Xu & Prince); off gives the thesis's 1/(sigma sqrt(2 pi)) peak"
    )


@dataclass(frozen=True)
class GVFParams:
    """Stage 7: the gradient vector flow U on the background domain (eq. 2.1)."""

    alpha: float = _p(0.2, "GVF smoothing weight alpha (dimensionless)", "", 1e-6, 1e3)
    h: float = _p(0.5, "background grid spacing", "sigma", 0.05, 4.0)
    margin: float = _p(0.15, "background padding around the template and the target", "L", 0.0, 5.0)
    adaptive: bool = _p(
        False,
        "build the background adaptively, refining where the GVF's a posteriori error "
        "estimate is large (needs the exact distance and the steady GVF)",
    )
    h_coarse: float = _p(2.0, "coarse grid spacing of an adaptive background", "sigma", 0.1, 16.0)
    budget: int = _p(60_000, "vertex budget of an adaptive background", "", 1000, 10**7)
    method: str = _p(
        "steady",
        "solve the steady state directly, or pseudo-time step it as the thesis does",
        choices=("steady", "pseudo-time"),
    )
    dt: float = _p(0.05, "pseudo-time step (thesis method only)", "L^2", 1e-6, 1e3)
    max_time_steps: int = _p(5000, "pseudo-time step limit (thesis method only)", "", 1, 10**6)


@dataclass(frozen=True)
class FlowParams:
    """Stage 8: the template's boundary driven by U, the interior by a weighted extension."""

    p: float = _p(
        2.0, "interior stiffness weight 1/Q^p (0: uniform, 2: quality-weighted)", "", 0.0, 8.0
    )
    interior: str = _p(
        "harmonic",
        "interior model: quality-weighted harmonic or linear-elastic extension, "
        "or Unicorn's nonlinear ElasticSmoother",
        choices=("harmonic", "elastic", "elastic-smoother"),
    )
    max_steps: int = _p(200, "flow step limit", "", 0, 100_000)
    step: float = _p(
        0.5, "largest boundary move per step, in boundary edge lengths", "h", 0.01, 5.0
    )
    volume_tol: float = _p(
        1e-4,
        "stop when the relative volume change per step falls below this (thesis)",
        "",
        0.0,
        1.0,
    )
    move_tol: float = _p(
        0.01, "stop when the largest boundary move per step falls below this", "h", 0.0, 1.0
    )
    stagnation: int = _p(
        8, "stop when the mean fit error has not improved for this many steps", "", 1, 10_000
    )
    coarse: bool = _p(
        True, "flow the template's coarse companion and carry its motion to the fine mesh"
    )


@dataclass(frozen=True)
class SnapParams:
    """Stage 9: boundary vertices to their closest points on the target, interior relaxed."""

    enabled: bool = _p(True, "snap the boundary onto the target after the flow")
    method: str = _p(
        "sphere",
        "how the boundary reaches the target: a fold-free map through a sphere with rims laid "
        "along mesh edges (feature-aware), or each vertex to its closest target point",
        choices=("sphere", "closest"),
    )
    equalise: int = _p(
        30, "area-equalising iterations of the target's sphere (sphere method)", "", 0, 10_000
    )
    cover: int = _p(
        25,
        "rounds in which parts of the target the mesh does not cover yet pull the nearest "
        "boundary vertices (sphere method; closest method: iterations of a two-way fit); if "
        "they leave inverted cells the map is made again without them (0: none)",
        "",
        0,
        1000,
    )
    smoothness: float = _p(
        1.0,
        "membrane weight of the two-way boundary fit (larger: stiffer, smoother)",
        "",
        1e-3,
        1e3,
    )
    increments: int = _p(
        2,
        "the snap's interior motion is done in this many increments with updated weights",
        "",
        1,
        100,
    )
    relax: int = _p(
        10, "tangential relaxation passes of the boundary on the target surface", "", 0, 1000
    )
    volume_match: bool = _p(
        True,
        "offset the snapped boundary along its normals so the mesh encloses the target's "
        "volume (a polyhedron inscribed in a curved surface is smaller; the offset is "
        "reported and is a small fraction of an edge)",
    )


@dataclass(frozen=True)
class SmoothParams:
    """Stage 10: quality optimisation that never lowers the minimum quality."""

    iterations: int = _p(5, "quality-smoothing passes over the interior vertices", "", 0, 1000)
    flips: bool = _p(
        True,
        "then flip the edges and faces of the poorest cells and merge crowded interior "
        "vertices (the mesh then has other cells than the template; a series does so on its "
        "first frame only, the others keep its cells)",
    )


@dataclass(frozen=True)
class FitParams:
    """Every parameter of one fit."""

    mode: str = _p(
        "default",
        "default: LV Studio's method; thesis: the thesis's Algorithm 2 as written",
        choices=("default", "thesis"),
    )
    template: str = _p(
        "auto",
        "template: auto (the ball or prolate spheroid closest to the target's shape), "
        "auto-3.8k, auto-200k, a shipped name (27.6k = the ball, prolate2-27.6k, ...) "
        "or a tetrahedral mesh file",
        "",
    )
    placement: PlacementParams = field(default_factory=PlacementParams)
    distance: DistanceParams = field(default_factory=DistanceParams)
    edge: EdgeMapParams = field(default_factory=EdgeMapParams)
    gvf: GVFParams = field(default_factory=GVFParams)
    flow: FlowParams = field(default_factory=FlowParams)
    snap: SnapParams = field(default_factory=SnapParams)
    smooth: SmoothParams = field(default_factory=SmoothParams)

    # -- flat views -------------------------------------------------------------------------

    def to_dict(self) -> dict[str, Any]:
        """Nested ``{stage: {name: value}}`` plus the top-level scalars (TOML layout)."""
        return dataclasses.asdict(self)

    def flat(self) -> dict[str, Any]:
        """``{"stage.name": value}`` for every parameter (top-level ones without a dot)."""
        out: dict[str, Any] = {}
        for key, value in self.to_dict().items():
            if isinstance(value, dict):
                out.update({f"{key}.{k}": v for k, v in value.items()})
            else:
                out[key] = value
        return out

    def with_overrides(self, overrides: dict[str, Any]) -> FitParams:
        """A copy with ``{"key": value}`` applied; values may be strings (from the CLI)."""
        nested = self.to_dict()
        for key, raw in overrides.items():
            full = resolve_key(key)
            spec = field_spec(full)
            value = coerce(full, spec, raw)
            if "." in full:
                stage, name = full.split(".")
                nested[stage][name] = value
            else:
                nested[full] = value
        return from_dict(nested)


def _stages() -> dict[str, type]:
    return {
        f.name: f.default_factory
        for f in fields(FitParams)
        if dataclasses.is_dataclass(f.default_factory)
        and f.default_factory is not dataclasses.MISSING
    }


def field_specs() -> dict[str, dataclasses.Field]:
    """``{"stage.name": Field}`` for every parameter, in declaration order."""
    out: dict[str, dataclasses.Field] = {}
    for f in fields(FitParams):
        if f.name in _stages():
            for g in fields(_stages()[f.name]):
                out[f"{f.name}.{g.name}"] = g
        else:
            out[f.name] = f
    return out


def field_spec(key: str) -> dataclasses.Field:
    return field_specs()[resolve_key(key)]


def resolve_key(key: str) -> str:
    """The full ``stage.name`` of ``key``; a bare name must be unambiguous."""
    specs = field_specs()
    if key in specs:
        return key
    matches = [k for k in specs if k.split(".")[-1] == key]
    if len(matches) == 1:
        return matches[0]
    if matches:
        raise ParameterError(f"parameter {key!r} is ambiguous: write one of {', '.join(matches)}")
    raise ParameterError(f"unknown parameter {key!r}; known: {', '.join(specs)}")


def coerce(key: str, spec: dataclasses.Field, raw: Any) -> Any:
    """``raw`` converted to the field's type and checked against its range/choices."""
    kind = type(spec.default)
    try:
        if kind is bool:
            if isinstance(raw, str):
                low = raw.strip().lower()
                if low not in ("true", "false", "1", "0", "yes", "no", "on", "off"):
                    raise ValueError(raw)
                value = low in ("true", "1", "yes", "on")
            elif isinstance(raw, bool):
                value = raw
            else:
                raise ValueError(raw)
        elif kind is int:
            if isinstance(raw, bool) or (isinstance(raw, float) and not raw.is_integer()):
                raise ValueError(raw)
            value = int(raw)
        elif kind is float:
            if isinstance(raw, bool):
                raise ValueError(raw)
            value = float(raw)
        else:
            value = str(raw)
    except (TypeError, ValueError):
        raise ParameterError(f"parameter {key} = {raw!r} is not a valid {kind.__name__}") from None
    meta = spec.metadata
    if meta.get("choices") and value not in meta["choices"]:
        raise ParameterError(
            f"parameter {key} = {value!r}; expected one of {', '.join(meta['choices'])}"
        )
    if kind in (int, float):
        if value != value or value in (float("inf"), float("-inf")):
            raise ParameterError(f"parameter {key} = {value!r} is not finite")
        lo, hi = meta.get("min"), meta.get("max")
        if (lo is not None and value < lo) or (hi is not None and value > hi):
            raise ParameterError(f"parameter {key} = {value!r} is outside [{lo}, {hi}]")
    return value


def from_dict(data: dict[str, Any], source: str = "parameters") -> FitParams:
    """Build :class:`FitParams` from the nested layout, validating every value."""
    stages = _stages()
    top: dict[str, Any] = {}
    for key, value in data.items():
        if key in stages:
            if not isinstance(value, dict):
                raise ParameterError(f"{source}: [{key}] must be a table")
            vals = {}
            for name, raw in value.items():
                full = f"{key}.{name}"
                if full not in field_specs():
                    raise ParameterError(f"{source}: unknown parameter {full!r}")
                vals[name] = coerce(full, field_specs()[full], raw)
            top[key] = stages[key](**vals)
        elif key in field_specs():
            top[key] = coerce(key, field_specs()[key], value)
        else:
            raise ParameterError(f"{source}: unknown parameter {key!r}")
    return FitParams(**top)


def load_preset(path: str | Path) -> FitParams:
    """Parameters from a TOML preset file, or a shipped preset's name (``assets/presets``).

    Keys the preset leaves out keep their defaults.
    """
    path = Path(path)
    shipped = presets()
    # A shipped name wins over a directory of that name (an output folder called "fine").
    if not path.is_file() and str(path) in shipped:
        path = shipped[str(path)]
    names = ", ".join(shipped) or "none"
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise ParameterError(f"{path}: preset file not found (shipped presets: {names})") from None
    except IsADirectoryError:
        raise ParameterError(f"{path}: a directory, not a preset file (shipped: {names})") from None
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as err:
        raise ParameterError(f"{path}: not a valid TOML preset: {err}") from None
    data.pop("description", None)
    return from_dict(data, source=str(path))


def to_toml(params: FitParams, description: str = "") -> str:
    """The parameters as a TOML preset (every key written, so a preset is self-contained)."""
    lines = []
    if description:
        lines.append(f"description = {_toml_value(description)}")
    nested = params.to_dict()
    for key, value in nested.items():
        if not isinstance(value, dict):
            lines.append(f"{key} = {_toml_value(value)}")
    for key, value in nested.items():
        if isinstance(value, dict):
            lines.append(f"\n[{key}]")
            lines.extend(f"{k} = {_toml_value(v)}" for k, v in value.items())
    return "\n".join(lines) + "\n"


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int | float):
        return repr(v)
    s = str(v).replace("\\", "\\\\").replace('"', '\\"')
    return f'"{s}"'


def parse_set(items: list[str]) -> dict[str, str]:
    """``["sigma=0.1", "p=2"]`` → ``{"sigma": "0.1", "p": "2"}`` (the CLI's ``--set``)."""
    out = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or not key.strip():
            raise ParameterError(f"--set {item!r}: expected key=value")
        out[key.strip()] = value.strip()
    return out


def resolve(preset: str | Path | None = None, overrides: dict[str, Any] | None = None) -> FitParams:
    """Defaults → preset → overrides, the CLI's and the GUI's one way to make parameters."""
    params = FitParams() if preset is None else load_preset(preset)
    return params.with_overrides(overrides or {})
