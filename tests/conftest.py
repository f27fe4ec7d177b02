"""Shared test configuration: headless rendering, deterministic hypothesis, sample paths."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

# Off-screen VTK without an X server uses EGL; Qt windows run under pytest-xvfb's Xvfb.
os.environ.setdefault("VTK_DEFAULT_OPENGL_WINDOW", "vtkEGLRenderWindow")
os.environ.setdefault("MPLBACKEND", "Agg")

try:
    from hypothesis import settings

    # Same examples on every run: a CI failure must be reproducible on a workstation.
    settings.register_profile("ci", derandomize=True, deadline=None, print_blob=True)
    settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "ci"))
except ImportError:  # pragma: no cover - hypothesis is a test extra
    pass

ROOT = Path(__file__).resolve().parents[1]
ASSETS = ROOT / "assets"


@pytest.fixture(scope="session")
def assets() -> Path:
    """The repository's ``assets/`` folder."""
    return ASSETS
