"""Array payloads in POSIX shared memory (``/dev/shm``), with exactly one owner at a time.

A worker streams a 27.6k-vertex mesh (0.66 MB of points, 1.2 MB of cell qualities) per step;
sending it through the pipe costs a pickle copy, two kernel copies and an unpickle copy. Instead
the worker writes each large array once into a segment and sends the segment's name; the
consumer maps it (no copy) and gets a read-only numpy array.

Ownership protocol
------------------
1. The worker creates ``lvs_<pid>_<token>_<n>`` (``token``: random per worker, so a reused
   pid never matches) and writes the array into it when it packs a message (a stage result at
   once, a step when it is about to be sent). The worker owns the segment until the message is
   written to the pipe; a packed message that will never be sent (dropped from the mailbox, or
   its consumer gone) has its segments unlinked by the worker.
2. Writing the message to the pipe hands the segments to the consumer.
3. The consumer maps each segment and unlinks its name at once, on receipt. The memory lives as
   long as the array (its mapping) does; the kernel frees it with the last mapping.
4. What a dead process could not hand over is swept by name: the consumer sweeps the worker's
   ``lvs_<pid>_<token>_*`` once the worker has ended and its pipe is drained; a worker whose
   consumer vanished sweeps its own before exiting; :func:`sweep_stale` removes the segments of
   creators that are no longer running (both ends killed at once).

Only Linux has ``/dev/shm`` as a listable tmpfs; elsewhere :func:`available` is false and
arrays travel inside the pickle. A segment that does not fit (``ENOSPC``) falls back the same
way for that array.
"""

from __future__ import annotations

import itertools
import mmap
import os
import secrets
from pathlib import Path

import numpy as np

SHM_DIR = Path("/dev/shm")
PREFIX = "lvs_"


def available() -> bool:
    """True if ``/dev/shm`` exists and is writable (Linux)."""
    return SHM_DIR.is_dir() and os.access(SHM_DIR, os.W_OK | os.X_OK)


def new_token() -> str:
    """A random 8-character segment-name token for one worker."""
    return secrets.token_hex(4)


class SegmentWriter:
    """Creates a worker's segments (worker side).

    Parameters
    ----------
    token : this worker's random token (the consumer sweeps by it).
    pid : the creating process (default: this one).
    """

    def __init__(self, token: str, pid: int | None = None):
        self.pid = os.getpid() if pid is None else pid
        self.token = token
        self._n = itertools.count()  # next() is atomic: the engine and the sender both write

    @property
    def pattern(self) -> str:
        return segment_pattern(self.pid, self.token)

    def write(self, a: np.ndarray) -> str | None:
        """Copy ``a`` (C order) into a new segment; its name, or ``None`` if it did not fit."""
        name = f"{PREFIX}{self.pid}_{self.token}_{next(self._n)}"
        path = SHM_DIR / name
        flat = np.ascontiguousarray(a).reshape(-1).view(np.uint8)
        fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
        try:
            view = memoryview(flat)
            done = 0
            while done < len(view):  # os.write may write less than asked for large buffers
                done += os.write(fd, view[done:])
        except OSError:
            os.unlink(path)
            return None
        finally:
            os.close(fd)
        return name

    def sweep(self) -> int:
        """Unlink every segment this writer created that is still named; how many."""
        return sweep(self.pid, self.token)


def take(name: str, shape: tuple[int, ...], dtype: np.dtype) -> np.ndarray:
    """Map segment ``name`` as a read-only array and unlink the name (consumer side).

    The returned array owns the mapping: the memory is released when the array (and every view
    of it) is garbage collected.
    """
    path = SHM_DIR / name
    fd = os.open(path, os.O_RDONLY)
    try:
        size = os.fstat(fd).st_size
        mm = mmap.mmap(fd, size, access=mmap.ACCESS_READ)
    finally:
        os.close(fd)
        os.unlink(path)
    count = int(np.prod(shape, dtype=np.int64))
    return np.frombuffer(mm, dtype=dtype, count=count).reshape(shape)


def unlink(names) -> None:
    """Unlink segments that will never be sent (dropped messages)."""
    for name in names:
        (SHM_DIR / name).unlink(missing_ok=True)


def segment_pattern(pid: int, token: str) -> str:
    return f"{PREFIX}{pid}_{token}_*"


def sweep(pid: int, token: str) -> int:
    """Unlink the segments of worker ``pid``/``token`` still named; how many there were."""
    if not available():
        return 0
    found = list(SHM_DIR.glob(segment_pattern(pid, token)))
    for p in found:
        p.unlink(missing_ok=True)
    return len(found)


def segments() -> list[str]:
    """Names of every LV Studio segment in ``/dev/shm`` (sorted), e.g. for leak tests."""
    if not available():
        return []
    return sorted(p.name for p in SHM_DIR.glob(f"{PREFIX}*"))


def sweep_stale() -> int:
    """Unlink segments whose creating process is no longer running; how many."""
    n = 0
    for name in segments():
        try:
            pid = int(name[len(PREFIX) :].split("_", 1)[0])
        except ValueError:
            continue
        if not _running(pid):
            (SHM_DIR / name).unlink(missing_ok=True)
            n += 1
    return n


def _running(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # someone else's process: running
        return True
    return True
