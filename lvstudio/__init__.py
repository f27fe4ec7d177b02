"""LV Studio: tagged tetrahedral left-ventricle meshes from whole-heart surface models.

A template tetrahedral mesh is deformed onto the left-ventricle surface extracted from a
whole-heart surface model, under a gradient-vector-flow force computed on a fixed background
domain, so that every frame of a cardiac cycle gets a mesh with the same connectivity.

The engine (:mod:`lvstudio.engine`) is numpy/scipy only; :mod:`lvstudio.workers` runs it in
processes; :mod:`lvstudio.gui` draws what the workers stream.
"""

from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("lvstudio")
except PackageNotFoundError:  # running from a source tree that was never installed
    __version__ = "0.0.0+unknown"

# The API is imported on first use, so that ``import lvstudio`` (and the CLI's start-up) stays
# light and worker processes import only what they run.
_API = {
    "fit": "lvstudio.api",
    "fit_file": "lvstudio.api",
    "fit_series": "lvstudio.series",
    "load_target": "lvstudio.api",
    "write_fit": "lvstudio.api",
    "read_surface": "lvstudio.engine.surface_io",
    "FitParams": "lvstudio.engine.params",
    "FitResult": "lvstudio.engine.pipeline",
}

__all__ = ["__version__", *_API]


def __getattr__(name: str):
    if name in _API:
        import importlib

        return getattr(importlib.import_module(_API[name]), name)
    raise AttributeError(f"module 'lvstudio' has no attribute {name!r}")
