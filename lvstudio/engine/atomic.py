"""Atomic file output: a reader never sees a half-written file, a crash never leaves one.

Everything LV Studio writes goes through :func:`atomic_path`: the data is written to a temporary
file in the destination's folder and renamed over the destination only once it is complete
(``os.replace`` is atomic on POSIX and Windows within one file system).
"""

from __future__ import annotations

import contextlib
import json
import os
import tempfile
from collections.abc import Iterator
from pathlib import Path

from .errors import InputError


@contextlib.contextmanager
def atomic_path(path: str | Path, *, forbid: tuple[str | Path, ...] = ()) -> Iterator[Path]:
    """Yield a temporary path next to ``path``; on success rename it onto ``path``.

    The temporary file keeps ``path``'s suffix so that writers that choose a format by
    extension (meshio) choose the right one. On an exception the temporary file is removed and
    ``path`` is left as it was.

    Parameters
    ----------
    path : the destination.
    forbid : inputs that must never be overwritten; writing onto one is an :class:`InputError`.
    """
    path = Path(path)
    for f in forbid:
        if Path(f).exists() and path.exists() and os.path.samefile(f, path):
            raise InputError(f"{path}: refusing to overwrite the input file")
    folder = path.parent if str(path.parent) else Path(".")
    if not folder.is_dir():
        raise InputError(f"{path}: the folder {folder} does not exist")
    if not os.access(folder, os.W_OK):
        raise InputError(f"{path}: the folder {folder} is not writable")
    fd, tmp = tempfile.mkstemp(prefix=f".{path.stem}.", suffix=path.suffix, dir=folder)
    os.close(fd)
    tmp_path = Path(tmp)
    try:
        yield tmp_path
        # mkstemp makes the file private (0600); give it the mode a plain open() would, so a
        # solver running under another account can read the mesh.
        os.chmod(tmp_path, 0o666 & ~_umask())
        os.replace(tmp_path, path)
    except BaseException:
        tmp_path.unlink(missing_ok=True)
        raise


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def write_text(path: str | Path, text: str, **kw) -> None:
    """Write ``text`` to ``path`` atomically."""
    with atomic_path(path, **kw) as tmp:
        tmp.write_text(text, encoding="utf-8")


def write_json(path: str | Path, data, **kw) -> None:
    """Write ``data`` as indented JSON (keys in insertion order) to ``path`` atomically.

    NaN and infinities are not JSON: pass data through
    :func:`lvstudio.engine.writers.jsonable` first (it maps them to ``null``).
    """
    write_text(path, json.dumps(data, indent=2, allow_nan=False) + "\n", **kw)
