"""The time series of a moving mesh: one XDMF file + one HDF5 file, appended frame by frame.

One connectivity for the whole series, the geometry per frame: what an ALE flow solver with a
moving wall reads, and what ParaView plays. Layout of ``<stem>.h5``::

    /mesh/tets (m, 4) int64       /mesh/facets (b, 3) int64     /mesh/facet_tags (b,) int32
    /frames/<k>/points (n, 3) float64
    /frames/<k>/displacement (n, 3)   x_k - x_0
    /frames/<k>/velocity (n, 3)       (x_k - x_{k-1}) / (t_k - t_{k-1}); 0 at frame 0
    /frames/<k>/<name>                further point data

``velocity`` at frame k is the constant mesh velocity over the interval that ends at t_k (what
a first-order ALE step from t_{k-1} to t_k uses). ``<stem>.xdmf`` holds two temporal
collections whose frames all reference ``/mesh/tets`` (resp. ``/mesh/facets``) -- written once
-- and their frame's geometry: "facets" (the boundary triangles with cell data ``tag``) and,
last, "volume" (the tets with the point data). meshio's ``TimeSeriesReader`` takes the last
collection: it reads the tets, the frame-0 points and every frame's point data (so
``x_k = x_0 + displacement_k``), not the per-frame geometry. The markers are an
``Information`` element and an attribute of ``/mesh``.

The XML is the commit record: after each frame the HDF5 file is closed and the XML is rewritten
atomically, so a crash between frames leaves a valid series of the frames finished so far.
HDF5 is not journaled: a crash *during* a frame's write can still damage the HDF5 file.
"""

from __future__ import annotations

import json
import logging
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path
from xml.etree import ElementTree as ET

import h5py
import numpy as np

from .atomic import atomic_path, write_text
from .errors import InputError

log = logging.getLogger(__name__)

RESERVED = ("points", "displacement", "velocity")
_COMPRESSED = {"compression": "gzip", "compression_opts": 4, "shuffle": True}


@dataclass(frozen=True)
class _Frame:
    time: float
    names: list[str]


class XdmfSeriesWriter:
    """Append the frames of a moving mesh to ``<stem>.xdmf`` + ``<stem>.h5``.

    Parameters
    ----------
    path : the ``.xdmf`` file; the HDF5 file is ``path.with_suffix(".h5")``.
    tets : (m, 4) int, the connectivity of every frame.
    facets : (b, 3) int, the boundary triangles.
    facet_tags : (b,) int, 0 wall, 1 mitral, 2 aortic, k further caps.
    markers : {tag: name}.
    forbid : inputs that must not be overwritten.
    resume : continue the series already at ``path`` (its connectivity must be ``tets``)
        instead of starting a new one.

    Examples
    --------
    >>> w = XdmfSeriesWriter("lv.xdmf", tets, facets, tags, {0: "wall"})  # doctest: +SKIP
    >>> for t, x in zip(times, frames):  # doctest: +SKIP
    ...     w.append(t, x)
    """

    def __init__(
        self,
        path: str | Path,
        tets: np.ndarray,
        facets: np.ndarray,
        facet_tags: np.ndarray,
        markers: Mapping[int, str] | None = None,
        *,
        forbid: tuple[str | Path, ...] = (),
        resume: bool = False,
    ):
        self.path = Path(path)
        if self.path.suffix.lower() != ".xdmf":
            raise InputError(f"{self.path}: a time series is written as .xdmf")
        self.h5_path = self.path.with_suffix(".h5")
        self._forbid = tuple(forbid)
        self.tets = np.ascontiguousarray(tets, dtype=np.int64).reshape(-1, 4)
        self.facets = np.ascontiguousarray(facets, dtype=np.int64).reshape(-1, 3)
        self.facet_tags = np.ascontiguousarray(facet_tags, dtype=np.int32)
        if self.facet_tags.shape != (len(self.facets),):
            raise ValueError(
                f"len(facets) = {len(self.facets)}, but facet_tags has shape "
                f"{self.facet_tags.shape}"
            )
        self.markers = {str(k): str(v) for k, v in (markers or {}).items()}
        self._frames: list[_Frame] = []
        self._shapes: dict[str, tuple[int, ...]] = {}
        self._first: np.ndarray | None = None
        self._last: np.ndarray | None = None
        if resume and self.path.exists():
            self._resume()
        else:
            self._create()

    @property
    def n_frames(self) -> int:
        return len(self._frames)

    @property
    def frames(self) -> tuple[_Frame, ...]:
        """The committed frames: their times and point-data names."""
        return tuple(self._frames)

    @property
    def shapes(self) -> dict[str, tuple[int, ...]]:
        """{name: shape} of each frame's point data."""
        return dict(self._shapes)

    @property
    def paths(self) -> list[Path]:
        return [self.path, self.h5_path]

    def _create(self) -> None:
        with atomic_path(self.h5_path, forbid=self._forbid) as tmp:
            with h5py.File(tmp, "w") as f:
                # Connectivity compresses well and is written once; frames stay uncompressed
                # (gzip saves ~25 % on float coordinates at ~10x the write time).
                for name in ("tets", "facets", "facet_tags"):
                    f.create_dataset(f"mesh/{name}", data=getattr(self, name), **_COMPRESSED)
                f["mesh"].attrs["markers"] = json.dumps(self.markers)
            # The empty series first: a crash before the rename then leaves an empty series,
            # never a previous run's XML pointing into the new HDF5 file.
            self._commit()

    def _resume(self) -> None:
        tets, points, times, data = read_xdmf_series(self.path)
        if not np.array_equal(tets, self.tets):
            raise InputError(
                f"{self.path}: cannot resume, its connectivity ({len(tets)} tets) differs "
                f"from this mesh's ({len(self.tets)} tets)"
            )
        names = list(data)
        self._frames = [_Frame(float(t), names) for t in times]
        self._shapes = {name: v.shape[1:] for name, v in data.items()}
        if len(points):
            self._first, self._last = points[0], points[-1]
        log.info("resuming %s after %d frames", self.path, len(times))

    def append(
        self, time: float, points: np.ndarray, point_data: Mapping[str, np.ndarray] | None = None
    ) -> None:
        """Write one frame and commit it.

        Parameters
        ----------
        time : the frame's time, larger than the previous frame's.
        points : (n, 3) float64, the frame's vertex positions.
        point_data : {name: (n, ...) array}, further per-vertex data; the names must be the same
            in every frame and differ from ``points``, ``displacement``, ``velocity``.
        """
        x = np.ascontiguousarray(points, dtype=np.float64)
        time, k = float(time), len(self._frames)
        extra = {str(n): np.asarray(v, dtype=np.float64) for n, v in (point_data or {}).items()}
        self._check(k, time, x, extra)
        first = x if self._first is None else self._first
        last = x if self._last is None else self._last
        dt = time - self._frames[-1].time if k else 1.0
        data = {"displacement": x - first, "velocity": (x - last) / dt, **extra}
        with h5py.File(self.h5_path, "a") as f:
            if str(k) in f.require_group("frames"):  # left over from an unfinished frame
                del f[f"frames/{k}"]
            g = f.create_group(f"frames/{k}")
            g["points"] = x
            for name, v in data.items():
                g[name] = v
        self._frames.append(_Frame(time, list(data)))
        self._shapes = {name: v.shape for name, v in data.items()}
        self._first, self._last = first, x
        self._commit()

    def _check(self, k: int, time: float, x: np.ndarray, extra: dict[str, np.ndarray]) -> None:
        if x.ndim != 2 or x.shape[1] != 3:
            raise ValueError(f"frame {k}: points must have shape (n, 3), got {x.shape}")
        if self._first is not None and x.shape != self._first.shape:
            raise ValueError(f"frame {k}: points {x.shape}, frame 0 had {self._first.shape}")
        if k and not time > self._frames[-1].time:
            raise InputError(
                f"{self.path}: frame {k} at t = {time} does not follow t = {self._frames[-1].time}"
            )
        if bad := [n for n in extra if n in RESERVED]:
            raise ValueError(f"point data names {bad} are reserved for the writer")
        if bad := [n for n, v in extra.items() if len(v) != len(x)]:
            raise ValueError(f"frame {k}: len(points) = {len(x)}, but {bad} differ in length")
        if k and sorted(extra) != sorted(set(self._frames[0].names) - set(RESERVED)):
            raise ValueError(f"frame {k}: point data {sorted(extra)} differ from frame 0's")

    def _commit(self) -> None:
        n = len(self._first) if self._first is not None else 0
        xml = _series_xml(self, self.h5_path.name, n)
        write_text(self.path, xml, forbid=self._forbid)


def write_xdmf_series(
    path: str | Path,
    tets: np.ndarray,
    facets: np.ndarray,
    facet_tags: np.ndarray,
    points_per_frame: Iterable[np.ndarray],
    times: Iterable[float],
    point_data_per_frame: Mapping[str, Iterable[np.ndarray]] | None = None,
    markers: Mapping[int, str] | None = None,
    *,
    forbid: tuple[str | Path, ...] = (),
) -> list[Path]:
    """Write a whole series: ``points_per_frame`` ((n, 3) arrays, a sequence or an iterator)
    at ``times``, with ``point_data_per_frame`` {name: one (n, ...) array per frame}.

    Returns the ``.xdmf`` and ``.h5`` paths. Frames are committed one by one (see
    :class:`XdmfSeriesWriter`), so an iterator that fails midway leaves the frames before it.
    """
    writer = XdmfSeriesWriter(path, tets, facets, facet_tags, markers, forbid=forbid)
    times = [float(t) for t in times]
    columns = {name: iter(seq) for name, seq in (point_data_per_frame or {}).items()}
    for k, x in enumerate(points_per_frame):
        if k >= len(times):
            raise ValueError(f"more frames than the {len(times)} times")
        writer.append(times[k], x, {name: next(it) for name, it in columns.items()})
    if writer.n_frames != len(times):
        raise ValueError(f"{writer.n_frames} frames for {len(times)} times")
    return writer.paths


def _data_item(ref: str, shape: tuple[int, ...], dtype: np.dtype) -> ET.Element:
    kind = "Float" if np.issubdtype(dtype, np.floating) else "Int"
    return _element(
        "DataItem",
        ref,
        DataType=kind,
        Dimensions=" ".join(str(s) for s in shape),
        Format="HDF",
        Precision=str(np.dtype(dtype).itemsize),
    )


def _element(tag: str, text: str | None = None, **attrs: str) -> ET.Element:
    e = ET.Element(tag, attrs)
    e.text = text
    return e


def _attribute_type(shape: tuple[int, ...]) -> str:
    if len(shape) == 1:
        return "Scalar"
    return {3: "Vector", 6: "Tensor6", 9: "Tensor"}.get(shape[1], "Matrix")


def _series_xml(w: XdmfSeriesWriter, h5: str, n: int) -> str:
    """The XML of ``w``'s committed frames, whose HDF5 file is ``h5`` and vertex count ``n``."""
    root = ET.Element("Xdmf", Version="3.0")
    domain = ET.SubElement(root, "Domain")
    domain.append(_element("Information", Name="markers", Value=json.dumps(w.markers)))
    # "volume" last: meshio's TimeSeriesReader reads the last temporal collection.
    facets, volume = (
        ET.SubElement(domain, "Grid", Name=name, GridType="Collection", CollectionType="Temporal")
        for name in ("facets", "volume")
    )
    f8, i8, i4 = np.dtype(np.float64), np.dtype(np.int64), np.dtype(np.int32)
    for k, frame in enumerate(w.frames):
        points = f"{h5}:/frames/{k}/points"
        triangles = _data_item(f"{h5}:/mesh/facets", w.facets.shape, i8)
        grid = _grid(facets, f"facets_{k}", frame.time, "Triangle", triangles, (points, n))
        tag = ET.SubElement(grid, "Attribute", Name="tag", AttributeType="Scalar", Center="Cell")
        tag.append(_data_item(f"{h5}:/mesh/facet_tags", w.facet_tags.shape, i4))
        tets = _data_item(f"{h5}:/mesh/tets", w.tets.shape, i8)
        grid = _grid(volume, f"volume_{k}", frame.time, "Tetrahedron", tets, (points, n))
        for name in frame.names:
            shape = w.shapes[name]
            att = ET.SubElement(
                grid, "Attribute", Name=name, AttributeType=_attribute_type(shape), Center="Node"
            )
            att.append(_data_item(f"{h5}:/frames/{k}/{name}", shape, f8))
    ET.indent(root)
    return '<?xml version="1.0"?>\n' + ET.tostring(root, encoding="unicode") + "\n"


def _grid(
    parent: ET.Element,
    name: str,
    time: float,
    topology: str,
    cells: ET.Element,
    points: tuple[str, int],
) -> ET.Element:
    """A uniform grid at ``time``: ``cells`` of type ``topology`` over the ``(ref, n)`` points."""
    grid = ET.SubElement(parent, "Grid", Name=name, GridType="Uniform")
    grid.append(_element("Time", Value=repr(time)))
    n_cells = cells.get("Dimensions").split()[0]
    ET.SubElement(grid, "Topology", TopologyType=topology, NumberOfElements=n_cells).append(cells)
    geometry = _data_item(points[0], (points[1], 3), np.dtype(np.float64))
    ET.SubElement(grid, "Geometry", GeometryType="XYZ").append(geometry)
    return grid


def _parse(path: Path) -> tuple[ET.Element, ET.Element]:
    """The root and the "volume" collection of a series file, or :class:`InputError`."""
    try:
        root = ET.parse(path).getroot()
    except (OSError, ET.ParseError) as e:
        raise InputError(f"{path}: not a readable XDMF file: {e}") from e
    volume = root.find("Domain/Grid[@Name='volume']")
    if volume is None or volume.get("CollectionType") != "Temporal":
        raise InputError(f"{path}: no temporal collection named 'volume'")
    return root, volume


def _h5_ref(path: Path, item: ET.Element | None) -> tuple[Path, str]:
    if item is None or item.get("Format") != "HDF" or ":" not in (item.text or ""):
        raise InputError(f"{path}: expected an HDF5 DataItem 'file.h5:/dataset'")
    name, _, dataset = item.text.strip().partition(":")
    return path.parent / name, dataset


def read_xdmf_series(
    path: str | Path,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, dict[str, np.ndarray]]:
    """Read a series written by :class:`XdmfSeriesWriter`.

    Returns
    -------
    tets : (m, 4) int64, the one connectivity of every frame.
    points : (T, n, 3) float64, the geometry of each frame.
    times : (T,) float64.
    point_data : {name: (T, n, ...) float64}, including ``displacement`` and ``velocity``.

    Raises
    ------
    InputError : not such a series, or frames with different connectivities.
    """
    path = Path(path)
    _, volume = _parse(path)
    grids = volume.findall("Grid")
    refs = {_h5_ref(path, g.find("Topology/DataItem")) for g in grids}
    if len(refs) > 1:
        raise InputError(f"{path}: the frames do not share one connectivity: {sorted(refs)}")
    files: dict[Path, h5py.File] = {}

    def read(item: ET.Element | None) -> np.ndarray:
        h5, dataset = _h5_ref(path, item)
        if h5 not in files:
            files[h5] = h5py.File(h5, "r")
        try:
            return files[h5][dataset][()]
        except KeyError as e:
            raise InputError(f"{path}: {h5.name} has no dataset {dataset}") from e

    try:
        if not grids:
            h5 = path.with_suffix(".h5")
            with h5py.File(h5, "r") as f:
                tets = f["mesh/tets"][()]
            return tets, np.zeros((0, 0, 3)), np.zeros(0), {}
        tets = read(grids[0].find("Topology/DataItem"))
        times = np.array([float(g.find("Time").get("Value")) for g in grids])
        points = np.stack([read(g.find("Geometry/DataItem")) for g in grids])
        names = [a.get("Name") for a in grids[0].findall("Attribute")]
        data = {
            name: np.stack([read(g.find(f"Attribute[@Name='{name}']/DataItem")) for g in grids])
            for name in names
        }
    finally:
        for f in files.values():
            f.close()
    return tets.astype(np.int64), points, times, data


def read_xdmf_facets(path: str | Path) -> tuple[np.ndarray, np.ndarray, dict[int, str]]:
    """The boundary ``facets (b, 3) int64``, their ``tags (b,) int32`` and the markers
    {tag: name} of a series written by :class:`XdmfSeriesWriter`."""
    path = Path(path)
    root, _ = _parse(path)
    info = root.find("Domain/Information[@Name='markers']")
    markers = json.loads(info.get("Value")) if info is not None else {}
    markers = {int(k): v for k, v in markers.items()}
    h5 = path.with_suffix(".h5")
    try:
        with h5py.File(h5, "r") as f:
            return f["mesh/facets"][()], f["mesh/facet_tags"][()], markers
    except (OSError, KeyError) as e:
        raise InputError(f"{h5}: no facets in this series file: {e}") from e
