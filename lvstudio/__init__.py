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
