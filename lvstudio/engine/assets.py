"""Where the bundled data lives: templates, presets, samples and the phantom series.

The repository's top-level ``assets/`` folder is installed as the package ``lvstudio.assets``
(see ``pyproject.toml``), so the same names work from a source tree and from a wheel.
"""

from __future__ import annotations

from importlib.resources import files
from pathlib import Path

from .errors import InputError


def assets_dir() -> Path:
    """The folder of the bundled assets."""
    try:
        root = Path(str(files("lvstudio.assets")))
        if root.is_dir():
            return root
    except ModuleNotFoundError:
        pass
    return Path(__file__).resolve().parents[2] / "assets"


def asset_path(*parts: str) -> Path:
    """The path of a bundled asset, e.g. ``asset_path("presets", "thesis.toml")``."""
    path = assets_dir().joinpath(*parts)
    if not path.exists():
        raise InputError(f"bundled asset {'/'.join(parts)} not found under {assets_dir()}")
    return path


def presets() -> dict[str, Path]:
    """The shipped presets, ``{name: path}``."""
    folder = assets_dir() / "presets"
    return {p.stem: p for p in sorted(folder.glob("*.toml"))} if folder.is_dir() else {}
