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


# -- the fitting pipeline: one fit per sample, shared by the pipeline, API, event and CLI tests --

from dataclasses import dataclass  # noqa: E402  (these fixtures were added below the original)


@dataclass(frozen=True)
class Sample:
    """A whole-heart surface file and the face range of its LV."""

    path: Path
    faces: str


#: The 3.8k-class template (the ball or the prolate spheroid the target's shape asks for): a fit
#: takes ~6 s, against ~30 s with the default 27.6k-class template.
QUICK = {"template": "auto-3.8k"}


@dataclass
class RecordedFit:
    """A fit, every event it yielded, and the boundary map its snap made."""

    target: object  # lvstudio.engine.target.Target
    result: object  # lvstudio.engine.pipeline.FitResult
    events: list
    #: ``(BoundaryTopology, BoundaryMap)`` of the fine template's boundary, mapped onto the
    #: target through the sphere with the flowed boundary as the proxy (the pipeline's own call)
    boundary_map: tuple | None = None


@dataclass(frozen=True)
class CliRun:
    """What ``lvstudio.cli.main`` returned and printed."""

    code: int
    stdout: str
    stderr: str


def run_cli(argv: list[str]) -> CliRun:
    """``lvstudio.cli.main(argv)`` with stdout/stderr captured; argparse's exits are returned
    as codes (usable in session fixtures, where ``capsys`` is not)."""
    import contextlib
    import io

    from lvstudio.cli import main

    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        try:
            code = main([str(a) for a in argv])
        except SystemExit as stop:
            code = stop.code
    return CliRun(int(code), out.getvalue(), err.getvalue())


def modules_after(code: str) -> set[str]:
    """The modules a fresh interpreter has loaded once it has run ``code``."""
    import subprocess
    import sys

    code += "\nimport sys; print(' '.join(sorted(sys.modules)))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    return set(out.stdout.split())


@pytest.fixture(scope="session")
def loaded_by():
    """:func:`modules_after`: what a fresh interpreter imports to run some code."""
    return modules_after


def record_fit(target, **overrides) -> RecordedFit:
    """Fit ``target`` with the 3.8k-class template (plus ``overrides``), keeping the events and
    the boundary map. Inverted cells do not raise here: tests check them."""
    from lvstudio.api import fit
    from lvstudio.engine import pipeline

    events: list = []
    maps: list = []
    original = pipeline.map_boundary

    def spy(target, bnd, *args, **kwargs):
        maps.append((bnd, original(target, bnd, *args, **kwargs)))
        return maps[-1][1]

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(pipeline, "map_boundary", spy)
        result = fit(
            target, overrides=QUICK | overrides, on_event=events.append, allow_invalid=True
        )
    return RecordedFit(target, result, events, maps[-1] if maps else None)


@pytest.fixture(scope="session")
def quick() -> dict:
    """Overrides that select the 3.8k-class template."""
    return dict(QUICK)


@pytest.fixture(scope="session")
def cli():
    """:func:`run_cli`: run the command line in-process and capture what it prints."""
    return run_cli


@pytest.fixture(scope="session")
def ct_sample() -> Sample:
    """The CT whole heart in ``assets/samples`` (normalised coordinates); LV blood pool."""
    return Sample(ASSETS / "samples" / "wholeheart_ct.off", "13036-19553")


@pytest.fixture(scope="session")
def phantom_sample() -> Sample:
    """Frame t = 0 (end-diastole) of the synthetic phantom (millimetres); LV endocardium."""
    return Sample(ASSETS / "phantom" / "heart_t00.off", "1307-3968")


@pytest.fixture(scope="session")
def ct_target(ct_sample):
    from lvstudio.api import load_target

    return load_target(ct_sample.path, faces=ct_sample.faces)


@pytest.fixture(scope="session")
def phantom_target(phantom_sample):
    from lvstudio.api import load_target

    return load_target(phantom_sample.path, faces=phantom_sample.faces)


@pytest.fixture(scope="session")
def ct_fit(ct_target) -> RecordedFit:
    """The CT LV fitted with the 3.8k-class template (closed: no caps)."""
    return record_fit(ct_target)


@pytest.fixture(scope="session")
def phantom_fit(phantom_target) -> RecordedFit:
    """The phantom's end-diastolic LV fitted with the 3.8k-class template (mitral and aortic
    caps)."""
    return record_fit(phantom_target)


@pytest.fixture(scope="session")
def ellipsoid_validation(tmp_path_factory) -> tuple[CliRun, Path]:
    """``lvstudio validate ellipsoid --template 3.8k -o DIR``: the thesis's chapter-4 case,
    run once; returns what it printed and ``DIR``."""
    out = tmp_path_factory.mktemp("validate") / "ellipsoid"
    return run_cli(["validate", "ellipsoid", "--template", "3.8k", "-o", out]), out
