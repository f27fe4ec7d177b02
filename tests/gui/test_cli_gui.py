"""``lvstudio gui``: its options, and the screenshot mode the README's picture is made with."""

from __future__ import annotations

import subprocess
import sys

import pytest
from gui_helpers import CT, LV, ROOT, is_highlight, load_png

from lvstudio.cli import main


def test_gui_is_a_subcommand_with_the_documented_options(capsys):
    with pytest.raises(SystemExit) as ex:
        main(["gui", "--help"])
    assert ex.value.code == 0
    text = capsys.readouterr().out
    for option in ("--faces", "--preset", "--set", "--run", "--screenshot", "--screenshot-at"):
        assert option in text


def test_a_bad_window_size_is_a_one_line_error(capsys):
    assert main(["gui", "--size", "big"]) == 1
    assert "--size 'big': expected WIDTHxHEIGHT" in capsys.readouterr().err


@pytest.mark.gui
def test_screenshot_mode_saves_the_window_with_the_lv_highlighted(tmp_path):
    shot = tmp_path / "window.png"
    cmd = [
        sys.executable,
        "-m",
        "lvstudio",
        "gui",
        str(CT),
        "--faces",
        LV,
        "--screenshot",
        str(shot),
        "--size",
        "1400x900",
    ]
    done = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    image = load_png(shot)
    assert image.shape == (900, 1400, 3)
    red = is_highlight(image).mean()
    assert red > 0.002, f"{red:.2%} of the window shows the LV highlight"
