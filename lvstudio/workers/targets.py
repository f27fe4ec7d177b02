"""Jobs are named, not pickled: ``"package.module:function"`` plus picklable keyword arguments.

A name works the same in a local worker process and on a dask worker on another machine, and
keeps the worker's entry point free of whatever the caller has imported.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable
from typing import Any

from lvstudio.engine.errors import InputError


def resolve(target: str) -> Callable[..., Any]:
    """The callable named ``"module:attr[.attr...]"``.

    Raises :class:`InputError` for a malformed name, ``ImportError``/``AttributeError`` (with
    the name) when it does not exist.
    """
    module, sep, attr = target.partition(":")
    if not sep or not module or not attr:
        raise InputError(f"job target {target!r}: expected 'package.module:function'")
    obj: Any = importlib.import_module(module)
    for part in attr.split("."):
        try:
            obj = getattr(obj, part)
        except AttributeError:
            raise AttributeError(f"job target {target!r}: {module} has no {attr!r}") from None
    if not callable(obj):
        raise InputError(f"job target {target!r} is not callable")
    return obj


def is_generator(obj: Any) -> bool:
    """True for a generator (an engine pipeline) rather than a plain return value."""
    return hasattr(obj, "send") and hasattr(obj, "throw") and hasattr(obj, "close")


def call(target: str, kwargs: dict[str, Any]) -> Any:
    """Run ``target(**kwargs)`` here; a generator is exhausted and its return value returned."""
    from lvstudio.engine.events import run_to_end

    out = resolve(target)(**kwargs)
    return run_to_end(out) if is_generator(out) else out
