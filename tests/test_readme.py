"""The README's first screen: exactly two commands, and CI runs the second one verbatim."""

import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def first_screen_commands() -> list[str]:
    text = (ROOT / "README.md").read_text(encoding="utf-8")
    first = text.split("\n---\n", 1)[0]
    return [b.strip() for b in re.findall(r"```bash\n(.*?)```", first, flags=re.S)]


def test_the_first_screen_has_exactly_two_one_line_commands():
    cmds = first_screen_commands()
    assert len(cmds) == 2
    assert all("\n" not in c for c in cmds)
    assert "lvstudio fit assets/samples/" in cmds[0]
    assert "pytest" in cmds[1]


def test_ci_runs_the_readme_test_command():
    ci = (ROOT / ".ci" / "run").read_text(encoding="utf-8")
    assert first_screen_commands()[1] in ci.splitlines()


def test_the_first_screen_fits_on_a_screen():
    text = (ROOT / "README.md").read_text(encoding="utf-8")
    assert text.split("\n---\n", 1)[0].count("\n") <= 30
