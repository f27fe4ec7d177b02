"""Messages to bytes and back, with large numpy arrays moved through shared memory.

:func:`pack` pickles any message (protocol 5); every plain ``numpy.ndarray`` of at least
:data:`SHM_MIN_BYTES` anywhere inside it -- in an event's ``arrays``, in a ``FitResult``'s mesh
-- is written once into a shared-memory segment and pickled as a reference to it
(``persistent_id``). :func:`unpack` maps those segments back as read-only arrays and takes
ownership of them (:mod:`lvstudio.workers.shm` describes who unlinks what, and when).
"""

from __future__ import annotations

import io
import pickle
from dataclasses import dataclass
from types import MappingProxyType

import numpy as np

from . import shm

#: Arrays at least this large travel through shared memory; smaller ones inside the pickle,
#: where a segment's create/map/unlink would cost more than the copy it saves.
SHM_MIN_BYTES = 64 * 1024


@dataclass(frozen=True)
class Packed:
    """A pickled message and the segments it refers to (owned by whoever holds it)."""

    data: bytes
    segments: tuple[str, ...] = ()


class _Pickler(pickle.Pickler):
    def __init__(self, file, writer: shm.SegmentWriter | None):
        super().__init__(file, protocol=5)
        self._writer = writer
        self.segments: list[str] = []

    def persistent_id(self, obj):
        if (
            self._writer is not None
            and type(obj) is np.ndarray
            and obj.nbytes >= SHM_MIN_BYTES
            and not obj.dtype.hasobject
        ):
            name = self._writer.write(obj)
            if name is not None:
                self.segments.append(name)
                return (name, obj.shape, obj.dtype)
        return None

    def reducer_override(self, obj):
        # Events default their mappings to a read-only proxy, which pickle refuses.
        if type(obj) is MappingProxyType:
            return (dict, (dict(obj),))
        return NotImplemented


class _Unpickler(pickle.Unpickler):
    def persistent_load(self, pid):
        name, shape, dtype = pid
        return shm.take(name, shape, dtype)


def pack(msg, writer: shm.SegmentWriter | None = None) -> Packed:
    """Pickle ``msg``; large arrays go to new segments of ``writer`` (``None``: inline).

    If pickling fails, the segments already written are unlinked and the error propagates.
    """
    buf = io.BytesIO()
    p = _Pickler(buf, writer)
    try:
        p.dump(msg)
    except BaseException:
        shm.unlink(p.segments)
        raise
    return Packed(buf.getvalue(), tuple(p.segments))


def unpack(data: bytes):
    """The message in ``data``; the caller now owns its arrays (the segments are unlinked)."""
    return _Unpickler(io.BytesIO(data)).load()


def discard(packed: Packed) -> None:
    """Release a packed message that will never be sent."""
    shm.unlink(packed.segments)
