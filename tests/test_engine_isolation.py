"""The engine never imports Qt, pyvista or VTK (the design card's layering rule)."""

FORBIDDEN = ("PySide6", "PyQt5", "PyQt6", "pyvista", "pyvistaqt", "vtk", "vtkmodules")


def test_engine_imports_no_gui_or_vtk_module(loaded_by):
    loaded = loaded_by(
        "import pkgutil, importlib, lvstudio.engine as e\n"
        "for m in pkgutil.walk_packages(e.__path__, 'lvstudio.engine.'):\n"
        "    importlib.import_module(m.name)"
    )
    assert "lvstudio.engine.tetmesh" in loaded  # the walk really imported the engine
    bad = sorted(m for m in loaded if m.split(".")[0] in FORBIDDEN)
    assert not bad, f"importing lvstudio.engine pulled in {bad}"
