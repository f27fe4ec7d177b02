"""The GUI's Qt-free models: selection with undo/redo, series, parts, the run model, meshes."""

from __future__ import annotations

import subprocess
import sys
from types import SimpleNamespace

import numpy as np
import pytest
from gui_helpers import CT, LV, LV_FACES

from lvstudio.engine.errors import InputError, ParameterError
from lvstudio.engine.events import Event
from lvstudio.gui.state import (
    FittedMesh,
    Parameters,
    RunModel,
    Selection,
    Series,
    header_parts,
    load_frame,
    natural_key,
)

QT_MODULES = ("PySide6", "PyQt5", "PyQt6", "pyvista", "pyvistaqt", "vtk", "vtkmodules")


def test_models_and_worker_jobs_import_no_qt_or_vtk():
    # The models are Qt-free (napari's rule) and a worker importing the GUI's job module
    # does not pay for Qt or VTK (see ../shared/HEADLESS.md).
    code = (
        "import sys, lvstudio.gui.state, lvstudio.gui.jobs, lvstudio.gui.runner\n"
        "print(' '.join(sorted(sys.modules)))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    loaded = set(out.stdout.split())
    assert "lvstudio.gui.state" in loaded
    bad = sorted(m for m in loaded if m.split(".")[0] in QT_MODULES)
    assert not bad, f"Qt-free GUI modules pulled in {bad}"


def test_engine_and_workers_never_import_the_gui():
    code = (
        "import sys, pkgutil, importlib, lvstudio.engine, lvstudio.workers\n"
        "for pkg in (lvstudio.engine, lvstudio.workers):\n"
        "    for m in pkgutil.walk_packages(pkg.__path__, pkg.__name__ + '.'):\n"
        "        importlib.import_module(m.name)\n"
        "print(' '.join(sorted(sys.modules)))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert not [m for m in out.stdout.split() if m.startswith("lvstudio.gui")]


# -- selection ----------------------------------------------------------------------------------


def test_typing_an_edit_is_one_undo_step_and_redo_restores_it():
    sel = Selection()
    seen = []
    sel.changed.connect(lambda faces: seen.append(faces.size))
    for text in ("1", "1-2", "1-20"):  # the valid states of one edit's keystrokes
        sel.set_text(text, 100, coalesce=True)
    sel.end_edit()
    assert sel.text == "1-20"
    sel.set([50, 51])  # a pick: its own step
    assert sel.undo()
    assert sel.text == "1-20"
    assert sel.undo()
    assert sel.text == ""
    assert not sel.undo()
    assert sel.redo()
    assert sel.text == "1-20"
    assert sel.redo()
    assert sel.text == "50-51"
    assert not sel.redo()
    assert seen == [1, 2, 20, 2, 20, 0, 20, 2]


def test_a_new_change_after_undo_clears_redo_and_add_remove_combine():
    sel = Selection()
    sel.set(np.arange(10))
    sel.add([20, 21])
    assert sel.text == "0-9,20-21"
    sel.remove(np.arange(5))
    assert sel.text == "5-9,20-21"
    sel.undo()
    sel.set([3])
    assert not sel.can_redo
    assert sel.faces.dtype == np.int64


def test_invalid_text_raises_the_parser_message_and_keeps_the_selection():
    sel = Selection()
    sel.set_text("0-9", 100)
    with pytest.raises(InputError, match="out of range; the file has 100 faces"):
        sel.set_text("0-100", 100)
    with pytest.raises(InputError, match="reversed"):
        sel.set_text("9-0", 100)
    assert sel.text == "0-9"


# -- frames, parts, series ----------------------------------------------------------------------


def test_the_ct_sample_lists_its_seven_named_closed_parts_and_the_lv():
    frame = load_frame(CT)
    names = [p.name for p in frame.parts]
    assert len(frame.parts) == 7
    assert all(p.kind == "part" and p.closed for p in frame.parts)
    lv = frame.lv_part()
    assert lv is not None
    assert lv.name == "LV blood pool (endocardium)"
    np.testing.assert_array_equal(lv.faces, LV_FACES)
    assert names[0] == "LV myocardium (epicardial side)"
    # A triangle's component is the part it belongs to.
    np.testing.assert_array_equal(frame.component_faces(15000), LV_FACES)


def test_header_parts_reads_names_and_one_based_ranges():
    parts = header_parts(
        [
            "part 3: faces 10-19 (0-based, inclusive): LV blood pool",
            "LV faces 1-5 (1-based)",
            "no range here",
            "faces 10-5000: out of range",
        ],
        100,
    )
    assert [(p.name, p.ranges) for p in parts] == [
        ("LV blood pool", "10-19"),
        ("LV faces 1-5 (1-based)", "0-4"),
    ]


def test_series_opens_in_natural_order_and_a_bad_first_file_changes_nothing(tmp_path):
    paths = [tmp_path / f"heart_t{k}.off" for k in (10, 2, 1)]
    loaded = []

    def loader(p):
        loaded.append(p.name)
        if p.name == "bad_t0.off":
            raise InputError(f"{p}, line 1: bad magic")
        return SimpleNamespace(path=p)

    s = Series(loader)
    s.open(paths)
    assert [p.name for p in s.paths] == ["heart_t1.off", "heart_t2.off", "heart_t10.off"]
    assert s.index == 0
    assert loaded == ["heart_t1.off"]
    s.set_index(2)
    assert loaded[-1] == "heart_t10.off"
    with pytest.raises(InputError, match="line 1"):
        s.open([tmp_path / "bad_t0.off"])
    assert len(s) == 3
    assert s.index == 2
    assert natural_key("a9") < natural_key("a10")


def test_parameters_refuse_out_of_range_values_and_track_defaults():
    p = Parameters()
    changed = []
    p.changed.connect(changed.append)
    p.set("edge.sigma", 0.2)
    assert p.get("edge.sigma") == 0.2
    assert p.differs_from_default("edge.sigma")
    with pytest.raises(ParameterError, match="outside"):
        p.set("edge.sigma", 100.0)
    assert p.get("edge.sigma") == 0.2
    p.reset()
    assert changed == ["edge.sigma", None]
    assert "[edge]" in p.toml()


# -- the run model ---------------------------------------------------------------------------


def _msg(kind, event=None, **kw):
    return SimpleNamespace(
        kind=kind,
        event=event,
        result=kw.get("result"),
        text=kw.get("text", ""),
        traceback=kw.get("traceback", ""),
    )


def test_run_model_applies_stage_and_step_messages_in_one_notification():
    run = RunModel()
    notes = []
    run.changed.connect(notes.append)
    pts = np.zeros((4, 3))
    tets = np.array([[0, 1, 2, 3]])
    msgs = [
        _msg("started"),
        _msg(
            "stage",
            Event(
                "placement",
                "placed",
                0.05,
                arrays={"points": pts, "tets": tets, "facets": tets[:, :3]},
            ),
        ),
        _msg(
            "stage",
            Event(
                "background", "grid", 0.08, meta={"origin": [0, 0, 0], "h": 0.5, "shape": [2, 2, 2]}
            ),
        ),
        _msg("stage", Event("distance", "g", 0.15, arrays={"g": np.zeros(27)})),
    ] + [
        _msg(
            "step",
            Event(
                "flow",
                f"step {k}",
                0.3,
                step=k,
                arrays={"points": pts + k, "quality": np.ones(1)},
                scalars={"volume": 1.0 / k},
                meta={"mesh": "fine"},
            ),
        )
        for k in (1, 2, 3)
    ]
    aspects = run.apply(msgs)
    assert len(notes) == 1
    assert notes[0] == aspects
    assert {"placement", "grid", "field", "mesh", "step"} <= aspects
    assert run.status == "running"
    assert run.stage == "flow"
    assert [r["step"] for r in run.history] == [1.0, 2.0, 3.0]
    np.testing.assert_array_equal(run.mesh.points, pts + 3)
    assert run.grid["shape"] == [2, 2, 2]
    assert "g" in run.fields
    run.apply([_msg("error", text="worker process 7 exited with code 3", traceback="tb")])
    assert run.status == "failed"
    assert "code 3" in run.error
    assert run.log[-1] == ("error", "worker process 7 exited with code 3")
    run.reset()
    assert run.status == "idle"
    assert run.history == []
    assert notes[-1]


def test_fitted_mesh_reads_back_what_write_volume_mesh_wrote(tmp_path):
    from lvstudio.engine.tetmesh import TetMesh
    from lvstudio.engine.writers import write_volume_mesh

    pts = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]])
    tets = np.array([[0, 1, 2, 3]])
    facets = np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]])
    tags = np.array([0, 0, 1, 2])
    fit_error = np.array([0.1, 0.2, 0.3, 0.4])
    write_volume_mesh(
        tmp_path / "m.vtu",
        TetMesh(pts, tets),
        facets,
        tags,
        {0: "wall", 1: "mitral", 2: "aortic"},
        point_data={"fit_error": fit_error},
        cell_data={"quality": np.array([0.8])},
    )
    m = FittedMesh.read(tmp_path / "m.vtu")
    np.testing.assert_array_equal(m.points, pts)
    np.testing.assert_array_equal(m.tets, tets)
    np.testing.assert_array_equal(m.facets, facets)
    np.testing.assert_array_equal(m.facet_tags, tags)
    np.testing.assert_array_equal(m.fit_error, fit_error)
    np.testing.assert_array_equal(m.quality, [0.8])
    assert m.markers == {0: "wall", 1: "mitral", 2: "aortic"}


def test_lv_range_constant_matches_the_sample_header():
    assert load_frame(CT).lv_part().ranges == LV


def test_the_smooth_step_brings_the_cells_its_flips_made():
    run = RunModel()
    pts = np.array([[0, 0, 1.2], [0, 0, -1.2], [0, 1, 0], [-0.87, -0.5, 0], [0.87, -0.5, 0]])
    three = np.array([[0, 1, 3, 2], [0, 1, 4, 3], [0, 1, 2, 4]])
    two = np.array([[0, 2, 3, 4], [1, 2, 4, 3]])
    placed = {"points": pts, "tets": three, "facets": three[:, :3]}
    run.apply([_msg("started"), _msg("stage", Event("placement", "placed", 0.05, arrays=placed))])
    flipped = {"points": pts, "quality": np.ones(2), "tets": two, "facets": two[:, 1:]}
    aspects = run.apply([_msg("stage", Event("smooth", "optimised", 0.9, arrays=flipped))])
    assert "mesh" in aspects
    np.testing.assert_array_equal(run.mesh.tets, two)
    np.testing.assert_array_equal(run.mesh.facets, two[:, 1:])
    assert len(run.mesh.quality) == len(run.mesh.tets)
