"""Parameter sweeps: the grid, its validation, the ranking, the tables and the best preset."""

from __future__ import annotations

import csv
import itertools
import json

import pytest
import workers_helpers as wh

from lvstudio.cli import main
from lvstudio.engine.errors import ParameterError
from lvstudio.engine.params import FitParams, load_preset
from lvstudio.workers.sweep import CRITERIA, grid_points, parse_grid, rank

FAKE = "workers_helpers:fake_fit_file"
pytestmark = pytest.mark.usefixtures("no_orphans_no_leaks")


@pytest.fixture
def no_orphans_no_leaks():
    yield from wh.assert_clean_afterwards()


def test_the_grid_is_the_cartesian_product_first_key_slowest():
    axes, fixed = parse_grid(["sigma=0.05,0.1,0.2", "p=0,2", "mode=thesis"])
    assert [a.key for a in axes] == ["edge.sigma", "flow.p"]
    assert axes[0].values == (0.05, 0.1, 0.2)
    assert fixed == {"mode": "thesis"}
    points = grid_points(axes)
    assert points == [
        {"edge.sigma": s, "flow.p": p} for s, p in itertools.product((0.05, 0.1, 0.2), (0.0, 2.0))
    ]


@pytest.mark.parametrize(
    ("items", "message"),
    [
        (["sigma=0.05,abc"], r"edge\.sigma = 'abc' is not a valid float"),
        (["sigma=0.05,100"], r"edge\.sigma = 100\.0 is outside"),
        (["nosuch=1,2"], "unknown parameter 'nosuch'"),
        (["sigma=0.1,0.2", "edge.sigma=0.3"], r"edge\.sigma is given twice"),
        (["sigma=0.1,0.1"], "a value is repeated"),
        (["sigma"], "expected key=value"),
    ],
)
def test_a_bad_grid_is_refused_naming_the_key_and_value(items, message):
    with pytest.raises(ParameterError, match=message):
        parse_grid(items)


def _row(i, inverted, h1, h2, q, status="ok", **kw):
    return {
        "point": f"p{i}",
        "status": status,
        "inverted": inverted,
        "hausdorff_m2t_rel": h1,
        "hausdorff_t2m_rel": h2,
        "min_quality": q,
        **kw,
    }


def test_the_default_ranking_puts_valid_first_then_the_worse_hausdorff_then_quality():
    rows = [
        _row(0, 1, 0.01, 0.01, 0.9),  # best fit, but inverted cells
        _row(1, 0, 0.02, 0.05, 0.5),  # its worse Hausdorff is 0.05
        _row(2, 0, 0.04, 0.03, 0.2),  # 0.04
        _row(3, 0, 0.04, 0.01, 0.4),  # 0.04, better quality
        _row(4, None, None, None, None, status="failed"),
    ]
    order = [r["point"] for r in rank(rows)]
    assert order == ["p3", "p2", "p1", "p0", "p4"]
    assert [r["rank"] for r in rank(rows)] == [1, 2, 3, 4, 5]
    with pytest.raises(ParameterError, match="--rank-by 'best'"):
        rank(rows, "best")


@pytest.mark.parametrize("criterion", list(CRITERIA))
def test_every_criterion_ranks_valid_points_before_invalid_and_failed_ones(criterion):
    rows = [
        _row(0, 3, 0.01, 0.01, 0.9, fit_max_rel=0.01, fit_mean_rel=0.01, volume_rel_error=0.0),
        _row(1, 0, 0.2, 0.2, 0.1, fit_max_rel=0.2, fit_mean_rel=0.1, volume_rel_error=0.1),
        _row(2, None, None, None, None, status="failed"),
    ]
    assert [r["point"] for r in rank(rows, criterion)] == ["p1", "p0", "p2"]


def test_the_sweep_command_ranks_the_grid_and_writes_tables_and_the_best_preset(tmp_path, capsys):
    heart = wh.write_inputs(tmp_path, {"heart": ""})[0]
    out, best = tmp_path / "sweep", tmp_path / "best.toml"
    rc = main(
        [
            "sweep",
            str(heart),
            "--faces",
            "0-9",
            "--set",
            "sigma=0.05,0.1,0.2",
            "--set",
            "p=0,2",
            "--set",
            "iterations=3",
            "--workers",
            "2",
            "-o",
            str(out),
            "--write-best",
            str(best),
            "--fit-function",
            FAKE,
            "--no-progress",
        ]
    )
    assert rc == 0
    text = capsys.readouterr().out
    assert "ranked by hausdorff" in text
    doc = json.loads((out / "sweep.json").read_text())
    rows = doc["rows"]
    assert len(rows) == 6
    assert [r["rank"] for r in rows] == list(range(1, 7))
    # The fake fit: inverted iff sigma > 0.15 and p = 0; Hausdorff h = |sigma - 0.1| + 0.01 p
    # + 0.02 one way, 1.5 h the other way when p = 0. Worst of the two: (0.1, 0) 0.03,
    # (0.1, 2) 0.04, (0.05, 0) 0.105, (0.05, 2) 0.09, (0.2, 2) 0.14; (0.2, 0) is invalid.
    order = [(r["edge.sigma"], r["flow.p"]) for r in rows]
    assert order == [(0.1, 0.0), (0.1, 2.0), (0.05, 2.0), (0.05, 0.0), (0.2, 2.0), (0.2, 0.0)]
    assert [r["point"] for r in rank(rows)] == [r["point"] for r in rows]  # a fixed point
    with open(out / "sweep.csv") as f:
        table = list(csv.DictReader(f))
    assert [r["point"] for r in table] == [r["point"] for r in rows]
    assert {"edge.sigma", "flow.p", "hausdorff_m2t_rel", "min_quality", "time_s"} <= set(table[0])
    assert len(list((out / "points").glob("p*.vtu"))) == 6
    params = load_preset(best)
    assert params == FitParams().with_overrides({"sigma": 0.1, "p": 0, "iterations": 3})
    assert best.read_text().startswith('description = "best of a 6-point sweep')
