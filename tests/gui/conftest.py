"""GUI test setup: pytest-xvfb's X server, one themed QApplication, windows, reference images.

Reference images live in ``tests/gui/reference/``. Regenerate them after an intended change
of the views with::

    pytest tests/gui --regenerate-references        # or LVSTUDIO_REGENERATE_REFERENCES=1

and look at the new PNGs before committing them.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

import pytest

HERE = Path(__file__).resolve().parent
# Worker processes (spawn) inherit sys.path: they can import this folder's gui_test_jobs.
if str(HERE) not in sys.path:
    sys.path.insert(0, str(HERE))


def pytest_addoption(parser):
    parser.addoption(
        "--regenerate-references",
        action="store_true",
        default=False,
        help="rewrite tests/gui/reference/*.png from the current rendering",
    )


@pytest.fixture(scope="session")
def regenerate(request) -> bool:
    flag = request.config.getoption("--regenerate-references", default=False)
    return bool(flag) or os.environ.get("LVSTUDIO_REGENERATE_REFERENCES") == "1"


@pytest.fixture(scope="session")
def lv_app(qapp):
    """The test QApplication with LV Studio's style and palette (fixed look for images)."""
    from lvstudio.gui.app import application

    return application()


@pytest.fixture
def window(qtbot, tmp_path, lv_app):
    """A shown main window of fixed size with its own settings file."""
    from gui_helpers import make_window

    w = make_window(tmp_path / "settings.ini")
    qtbot.waitExposed(w)
    yield w
    w.shutdown()
    w.close()
