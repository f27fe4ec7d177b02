"""Strict reader and writer of OFF (Object File Format) triangle surfaces.

Grammar accepted by :func:`read_off` (Geomview's OFF, restricted to 3-D ASCII surfaces)::

    file    = magic counts vertex{nv} face{nf} [comments]
    magic   = [ST][C][N]OFF          OFF, COFF, NOFF, CNOFF, STOFF, STCNOFF, ...
    counts  = nv nf ne               non-negative integers, nf >= 1; ne (edges) is ignored
    vertex  = x y z [extras]         finite reals
    face    = n i_1 ... i_n [colour] n >= 3 integer indices 0 <= i < nv; 0, 3 or 4 colour values

``#`` starts a comment that runs to the end of its line. Tokens are separated by any
whitespace, blank lines included: the counts may share the line of the magic word, and the
coordinates of a plain ``OFF`` file may be split over lines. Only the end of a line tells how
many optional values there are, so three rules are tied to lines:

* a face is its count ``n`` and the rest of that line: the ``n`` indices, then 0, 3 or 4 colour
  values (integers or reals, checked to be numbers and ignored);
* with a prefix, a vertex's extras are the rest of the line of its ``z``: 3 normal components
  (``N``), 3 or 4 colour components (``C``), 2 texture coordinates (``ST``), checked to be
  numbers and ignored;
* after the last face only comments and blank lines may follow.

Refused, each with :class:`~lvstudio.engine.errors.OffFormatError` naming the file and line:
``4OFF``/``nOFF`` (not 3-D), ``OFF BINARY``, data that is not UTF-8 text or holds NUL bytes,
a header without faces, and anything that breaks the grammar. Faces with more than three
vertices become fans of triangles ``(i_1, i_k, i_k+1)``; ``Surface.face_source`` maps every
triangle to its face in the file, so face-index ranges keep referring to the file's faces.

Reading has two paths. A vectorised fast path tokenises the whole text with numpy and, for the
layouts writers produce (prefixed vertices and faces one per line), parses with array reshapes.
Whenever anything is unusual it declines, and a token-by-token slow path -- the reference for
the grammar above -- parses the unusual but valid layouts or raises the error that names the
line. Neither path allocates by the counts in the header before the data holds that many
tokens, so a header claiming 10^9 vertices in a tiny file fails at once.
"""

from __future__ import annotations

import math
import re
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ._arrays import ramp
from .atomic import atomic_path
from .errors import InputError, OffFormatError, ParameterError
from .surface import Surface

_MAGIC = re.compile(rb"(ST)?(C)?(N)?(4)?(n)?OFF")
_COMMENT = re.compile(rb"#[^\n]*")
_INT = re.compile(rb"[+-]?[0-9]+")
_REAL = re.compile(rb"[+-]?([0-9]+\.?[0-9]*|\.[0-9]+)([eE][+-]?[0-9]+)?")
_NON_FINITE = re.compile(rb"[+-]?(nan|inf|infinity)", re.IGNORECASE)
_FACE_COLOURS = (0, 3, 4)
#: Longer tokens are never numbers the fast path has to read; it leaves them to the slow path
#: rather than padding every token to their width.
_MAX_TOKEN = 64


def _byte_set(chars: bytes) -> np.ndarray:
    table = np.zeros(256, dtype=bool)
    table[list(chars)] = True
    return table


_SPACE = _byte_set(b" \t\n\r\v\f")
# NUL is the padding of the fixed-width token matrix, not a character of the token.
_INT_CHARS = _byte_set(b"\0+-0123456789")
_REAL_CHARS = _byte_set(b"\0+-.0123456789eE")


def read_input(path: str | Path) -> bytes:
    """The bytes of an input file; a missing or unreadable file is an :class:`InputError`."""
    try:
        return Path(path).read_bytes()
    except FileNotFoundError:
        raise InputError(f"{path}: no such file") from None
    except IsADirectoryError:
        raise InputError(f"{path}: is a folder, not a surface file") from None
    except OSError as err:
        raise InputError(f"{path}: cannot read the file: {err.strerror or err}") from None


def read_off(path: str | Path) -> Surface:
    """Read an OFF surface (see the module docstring for the grammar).

    Returns
    -------
    Surface
        ``points (nv, 3) float64`` in the file's units, ``faces (k, 3) int64`` (polygons
        fan-triangulated), ``face_source (k,) int64`` the file face of each triangle, no labels.

    Raises
    ------
    InputError
        The file is missing or unreadable.
    OffFormatError
        The file is not valid OFF; the message names the file, the line, what was expected
        and what was found.
    """
    return parse_off(read_input(path), path)


def parse_off(data: bytes, path: str | Path = "<bytes>") -> Surface:
    """Parse OFF text held in memory; ``path`` only names it in messages."""
    tokens = _Tokens.of(data)
    header = _header(tokens, data, path)
    parsed = _fast(tokens, header)
    points, faces, source = parsed if parsed is not None else _slow(tokens, header, path)
    return Surface(points, faces, face_source=source, path=str(path))


def fan_triangulate(counts: np.ndarray, connectivity: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Split polygons into fans of triangles ``(v_0, v_k, v_k+1)``.

    Parameters
    ----------
    counts : (m,) int
        Number of vertices of each polygon, all >= 3.
    connectivity : (counts.sum(),) int
        The polygons' vertex indices, one polygon after the other.

    Returns
    -------
    faces : (counts.sum() - 2 m, 3) int64
    source : (len(faces),) int64
        The polygon each triangle comes from.
    """
    counts = np.asarray(counts, dtype=np.int64)
    conn = np.asarray(connectivity, dtype=np.int64)
    if np.all(counts == 3):
        return conn.reshape(-1, 3), np.arange(len(counts), dtype=np.int64)
    first = np.cumsum(counts) - counts
    source = np.repeat(np.arange(len(counts), dtype=np.int64), counts - 2)
    base = first[source] + ramp(counts - 2)
    return np.stack([conn[first[source]], conn[base + 1], conn[base + 2]], axis=1), source


def write_off(
    path: str | Path,
    surface: Surface,
    comments: Sequence[str] = (),
    *,
    precision: int | None = None,
) -> None:
    """Write ``surface`` as OFF, atomically.

    Parameters
    ----------
    path : the destination; never the file ``surface`` was read from.
    surface : its triangles are written (labels and tags have no place in OFF).
    comments : lines written as ``# ...`` after the magic word, e.g. the face ranges of parts.
    precision : significant digits of the coordinates; ``None`` (default) writes the shortest
        text that reads back to the identical float64.
    """
    if precision is not None and not 1 <= precision <= 17:
        raise ParameterError(f"precision = {precision}: expected 1..17 significant digits")
    real = "%r" if precision is None else f"%.{precision}g"
    lines = ["OFF"]
    lines += [f"# {line}".rstrip() for text in comments for line in text.splitlines() or [""]]
    lines.append(f"{surface.n_points} {surface.n_faces} 0")
    # One format string per block: %-formatting a flat tuple runs in C, ~10x faster than rows.
    text = "\n".join(lines) + "\n"
    text += (f"{real} {real} {real}\n" * surface.n_points) % tuple(surface.points.ravel().tolist())
    text += ("3 %d %d %d\n" * surface.n_faces) % tuple(surface.faces.ravel().tolist())
    forbid = (surface.path,) if surface.path else ()
    with atomic_path(path, forbid=forbid) as tmp:
        tmp.write_bytes(text.encode("utf-8"))


@dataclass(frozen=True)
class _Tokens:
    """The whitespace-separated tokens of comment-stripped text.

    Attributes
    ----------
    text : the data with comments removed (newlines kept, so line numbers are the file's).
    buf : (b,) uint8 view of ``text``.
    start, stop : (t,) int64 byte offsets of each token in ``text``.
    line : (t,) int64 1-based line number of each token.
    first : (t,) bool, whether the token is the first of its line.
    line_end : (t,) int64 index of the first token on a later line (``t`` for the last line).
    n_lines : number of lines of the file.
    """

    text: bytes
    buf: np.ndarray
    start: np.ndarray
    stop: np.ndarray
    line: np.ndarray
    first: np.ndarray
    line_end: np.ndarray
    n_lines: int

    @classmethod
    def of(cls, data: bytes) -> _Tokens:
        text = _COMMENT.sub(b"", data)
        buf = np.frombuffer(text, dtype=np.uint8)
        space = np.concatenate([[True], _SPACE[buf], [True]])
        start = np.flatnonzero(space[:-1] & ~space[1:])
        stop = np.flatnonzero(~space[:-1] & space[1:])
        line = np.searchsorted(np.flatnonzero(buf == ord("\n")), start) + 1
        first = np.ones(len(line), dtype=bool)
        first[1:] = line[1:] != line[:-1]
        run_start = np.flatnonzero(first)
        line_end = np.append(run_start[1:], len(start))[np.cumsum(first) - 1]
        n_lines = data.count(b"\n") + (0 if data.endswith(b"\n") else 1)
        return cls(text, buf, start, stop, line, first, line_end, n_lines)

    def __len__(self) -> int:
        return len(self.start)

    def __getitem__(self, i: int) -> bytes:
        return self.text[self.start[i] : self.stop[i]]

    def show(self, i: int) -> str:
        """Token ``i`` quoted for a message (shortened, undecodable bytes escaped)."""
        s = self[i].decode("utf-8", "backslashreplace")
        return repr(s if len(s) <= 24 else s[:24] + "...")

    def runs(self, lo: int) -> tuple[np.ndarray, np.ndarray]:
        """(r,) first token index and (r,) token count of each line, from token ``lo`` on."""
        first = self.first[lo:].copy()
        first[:1] = True
        starts = lo + np.flatnonzero(first)
        return starts, self.line_end[starts] - starts

    def matrix(self, idx: np.ndarray) -> np.ndarray | None:
        """(len(idx), w) uint8: the tokens ``idx`` padded with NUL; None if one is too long."""
        start = self.start[idx]
        length = self.stop[idx] - start
        width = int(length.max(initial=1))
        if width > _MAX_TOKEN:
            return None
        cols = np.arange(width)
        pos = np.minimum(start[:, None] + cols, len(self.buf) - 1)
        return np.ascontiguousarray(np.where(cols < length[:, None], self.buf[pos], 0))


@dataclass(frozen=True)
class _Header:
    magic: str
    n_vertices: int
    n_faces: int
    #: Allowed numbers of extra values on a vertex's line; None for plain OFF (no extras).
    extras: tuple[int, ...] | None
    #: Index of the first vertex token.
    first: int


def _header(tok: _Tokens, data: bytes, path) -> _Header:
    if not len(tok):
        what = "the file is empty" if not data.strip() else "the file holds only comments"
        raise OffFormatError(path, None, f"{what}; expected the magic word 'OFF'")
    m = _MAGIC.fullmatch(tok[0])
    if m is None:
        raise OffFormatError(
            path,
            int(tok.line[0]),
            f"expected the magic word 'OFF' (optionally prefixed by ST, C, N), found {tok.show(0)}",
        )
    if m[4] or m[5]:
        raise OffFormatError(
            path,
            int(tok.line[0]),
            f"found {tok.show(0)}: only 3-D OFF is supported (4OFF and nOFF have 4 or n "
            "coordinates per vertex)",
        )
    if len(tok) > 1 and tok[1] == b"BINARY":
        raise OffFormatError(
            path, int(tok.line[1]), "binary OFF ('OFF BINARY') is not supported; use ASCII OFF"
        )
    _check_text(data, path)
    magic = tok[0].decode()
    nv, nf, _ = (_count(tok, k, path, magic, name) for k, name in enumerate(_COUNTS, 1))
    if nf == 0:
        raise OffFormatError(
            path, int(tok.line[2]), "the header declares 0 faces; expected a surface (>= 1 face)"
        )
    extras = None
    if m[1] or m[2] or m[3]:
        fixed = 3 * bool(m[3]) + 2 * bool(m[1])
        extras = (fixed + 3, fixed + 4) if m[2] else (fixed,)
    return _Header(magic, nv, nf, extras, first=4)


_COUNTS = ("vertices", "faces", "edges")


def _check_text(data: bytes, path) -> None:
    nul = data.find(b"\0")
    if nul >= 0:
        line = data.count(b"\n", 0, nul) + 1
        raise OffFormatError(path, line, "found a NUL byte: binary data, not OFF text")
    try:
        data.decode("utf-8")
    except UnicodeDecodeError as err:
        line = data.count(b"\n", 0, err.start) + 1
        raise OffFormatError(
            path,
            line,
            f"found byte 0x{data[err.start]:02x}, which is not UTF-8 text (binary data?)",
        ) from None


def _count(tok: _Tokens, k: int, path, magic: str, name: str) -> int:
    if k >= len(tok):
        raise OffFormatError(
            path,
            None,
            f"the file ends (line {tok.n_lines}) inside the header: expected the numbers of "
            f"vertices, faces and edges after {magic!r}, found {k - 1} of them",
        )
    if not _INT.fullmatch(tok[k]):
        raise OffFormatError(
            path,
            int(tok.line[k]),
            f"expected the number of {name} (a non-negative integer), found {tok.show(k)}",
        )
    value = int(tok[k])
    if value < 0:
        raise OffFormatError(
            path, int(tok.line[k]), f"the number of {name} must be >= 0, found {tok.show(k)}"
        )
    return value


def _numbers(tok: _Tokens, idx: np.ndarray, chars: np.ndarray, dtype) -> np.ndarray | None:
    """The tokens ``idx`` as ``dtype``, or None if one is not a number of that kind."""
    if not len(idx):
        return np.zeros(0, dtype=dtype)
    m = tok.matrix(idx)
    # The character check keeps out what Python's float()/int() (which numpy uses) accept but
    # OFF does not: "nan", "inf", "1_000", surrounding Unicode spaces.
    if m is None or not chars[m].all():
        return None
    try:
        return m.view(f"S{m.shape[1]}").ravel().astype(dtype)
    except (ValueError, OverflowError):
        return None


def _fast(tok: _Tokens, h: _Header):
    """Vectorised parse of the usual layouts: (points, faces, source), or None to decline."""
    nv, nf = h.n_vertices, h.n_faces
    if h.first + 3 * nv + 4 * nf > len(tok):
        return None  # the data cannot hold what the header claims: nothing is allocated
    if h.extras is None:
        f0 = h.first + 3 * nv
        values = _numbers(tok, np.arange(h.first, f0), _REAL_CHARS, np.float64)
        points = None if values is None else values.reshape(nv, 3)
    else:
        starts, lengths = tok.runs(h.first)
        if len(starts) <= nv or not np.isin(lengths[:nv], 3 + np.array(h.extras)).all():
            return None
        f0 = int(starts[nv])
        values = _numbers(tok, np.arange(h.first, f0), _REAL_CHARS, np.float64)
        points = None if values is None else values[(starts[:nv] - h.first)[:, None] + np.arange(3)]
    if points is None or not np.isfinite(points).all():
        return None

    starts, lengths = tok.runs(f0)
    if len(starts) != nf:
        return None
    counts = _numbers(tok, starts, _INT_CHARS, np.int64)
    if counts is None or (counts < 3).any():
        return None
    n_colour = lengths - 1 - counts
    if not np.isin(n_colour, _FACE_COLOURS).all():
        return None
    if n_colour.any():
        tail = np.repeat(starts + 1 + counts, n_colour) + ramp(n_colour)
        if _numbers(tok, tail, _REAL_CHARS, np.float64) is None:
            return None
    conn = _numbers(tok, np.repeat(starts + 1, counts) + ramp(counts), _INT_CHARS, np.int64)
    if conn is None or conn.min() < 0 or conn.max() >= nv:
        return None
    return (points, *fan_triangulate(counts, conn))


def _slow(tok: _Tokens, h: _Header, path):
    """Token-by-token parse: the reference for the grammar and the source of every error."""
    nv, nf = h.n_vertices, h.n_faces
    i = h.first
    points = []
    for v in range(nv):
        _need(tok, i + 2, path, f"{v} of the {nv} vertices")
        points.append([_real(tok, i + k, path, f"{'xyz'[k]} of vertex {v}") for k in range(3)])
        i += 3
        if h.extras is not None:
            end = int(tok.line_end[i - 1])
            if end - i not in h.extras:
                allowed = " or ".join(map(str, h.extras))
                raise OffFormatError(
                    path,
                    int(tok.line[i - 1]),
                    f"vertex {v} has {end - i} values after its coordinates on its line; "
                    f"{h.magic} vertices have {allowed}",
                )
            for k in range(i, end):
                _real(tok, k, path, f"an extra value of vertex {v}", finite=False)
            i = end
    counts, conn = [], []
    for f in range(nf):
        _need(tok, i, path, f"{f} of the {nf} faces")
        line, end = int(tok.line[i]), int(tok.line_end[i])
        n = _int(tok, i, path, f"the vertex count of face {f}")
        if n < 3:
            raise OffFormatError(path, line, f"face {f} has {n} vertices; expected at least 3")
        if n > end - i - 1:
            raise OffFormatError(
                path,
                line,
                f"face {f} declares {n} vertices but its line holds only {end - i - 1} values",
            )
        if end - i - 1 - n not in _FACE_COLOURS:
            raise OffFormatError(
                path,
                line,
                f"face {f} has {end - i - 1 - n} values after its {n} vertex indices; expected "
                "0, 3 or 4 colour values",
            )
        for k in range(i + 1, i + 1 + n):
            index = _int(tok, k, path, f"a vertex index of face {f}")
            if not 0 <= index < nv:
                raise OffFormatError(
                    path,
                    line,
                    f"vertex index {index} of face {f} is out of range: expected 0..{nv - 1} "
                    f"({nv} vertices)",
                )
            conn.append(index)
        for k in range(i + 1 + n, end):
            _real(tok, k, path, f"a colour value of face {f}", finite=False)
        counts.append(n)
        i = end
    if i < len(tok):
        raise OffFormatError(
            path,
            int(tok.line[i]),
            f"expected the end of the file after the {nf} faces the header declares, "
            f"found {tok.show(i)}",
        )
    faces, source = fan_triangulate(np.array(counts), np.array(conn))
    return np.array(points, dtype=np.float64).reshape(nv, 3), faces, source


def _need(tok: _Tokens, i: int, path, done: str) -> None:
    if i >= len(tok):
        raise OffFormatError(
            path,
            None,
            f"the file ends (line {tok.n_lines}) after {done} the header declares "
            f"(line {tok.line[1]})",
        )


def _real(tok: _Tokens, k: int, path, what: str, *, finite: bool = True) -> float:
    s = tok[k]
    if _REAL.fullmatch(s):
        x = float(s)
        if math.isfinite(x) or not finite:
            return x
    elif not _NON_FINITE.fullmatch(s):
        raise OffFormatError(
            path, int(tok.line[k]), f"expected a number for {what}, found {tok.show(k)}"
        )
    raise OffFormatError(
        path, int(tok.line[k]), f"expected a finite number for {what}, found {tok.show(k)}"
    )


def _int(tok: _Tokens, k: int, path, what: str) -> int:
    if not _INT.fullmatch(tok[k]):
        raise OffFormatError(
            path, int(tok.line[k]), f"expected an integer for {what}, found {tok.show(k)}"
        )
    return int(tok[k])
