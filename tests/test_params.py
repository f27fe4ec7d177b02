"""Fit parameters: defaults -> preset -> overrides, key resolution, validation, TOML presets."""

from __future__ import annotations

import dataclasses

import pytest

from lvstudio.engine.assets import presets
from lvstudio.engine.errors import ParameterError
from lvstudio.engine.params import (
    EdgeMapParams,
    FitParams,
    field_specs,
    from_dict,
    load_preset,
    parse_set,
    resolve,
    resolve_key,
    to_toml,
)


def write(tmp_path, text: str, name: str = "p.toml"):
    path = tmp_path / name
    path.write_text(text, encoding="utf-8")
    return path


# -- order: defaults -> preset -> overrides ---------------------------------------------------


def test_no_preset_and_no_overrides_are_the_defaults():
    assert resolve() == FitParams()
    assert resolve(None, {}) == FitParams()


def test_preset_overrides_defaults_and_set_overrides_preset(tmp_path):
    preset = write(tmp_path, 'template = "3.8k"\n[edge]\nsigma = 0.2\n[flow]\np = 0\n')
    from_preset = resolve(preset)
    assert from_preset.template == "3.8k"
    assert from_preset.edge.sigma == 0.2
    assert from_preset.flow.p == 0.0
    # What the preset leaves out keeps its default.
    assert from_preset.gvf == FitParams().gvf
    assert from_preset.edge.normalise == FitParams().edge.normalise

    both = resolve(preset, {"sigma": "0.3", "gvf.alpha": 0.5})
    assert both.edge.sigma == 0.3  # the override wins over the preset
    assert both.gvf.alpha == 0.5  # and over the default
    assert both.template == "3.8k"  # the preset still wins over the default
    assert both.flow.p == 0.0


def test_overrides_return_a_copy():
    base = FitParams()
    changed = base.with_overrides({"flow.max_steps": "3"})
    assert changed.flow.max_steps == 3
    assert base.flow.max_steps == FitParams().flow.max_steps


# -- keys -------------------------------------------------------------------------------------


def test_every_bare_name_that_is_unique_resolves_to_its_stage():
    specs = field_specs()
    names = [k.split(".")[-1] for k in specs]
    for full in specs:
        bare = full.split(".")[-1]
        if names.count(bare) == 1:
            assert resolve_key(bare) == full
        assert resolve_key(full) == full


def test_ambiguous_bare_name_raises_naming_every_candidate():
    candidates = [k for k in field_specs() if k.endswith(".method")]
    assert len(candidates) > 1  # placement, distance, gvf, snap all have one
    with pytest.raises(ParameterError, match="ambiguous") as err:
        FitParams().with_overrides({"method": "exact"})
    for full in candidates:
        assert full in str(err.value)


@pytest.mark.parametrize("key", ["sigmaa", "edge.alpha", "nostage.sigma"])
def test_unknown_key_raises_naming_it(key):
    with pytest.raises(ParameterError, match="unknown parameter") as err:
        FitParams().with_overrides({key: "1"})
    assert repr(key) in str(err.value)


def test_unknown_key_in_a_preset_names_the_file_and_the_key(tmp_path):
    preset = write(tmp_path, "[edge]\nsigmaa = 0.2\n")
    with pytest.raises(ParameterError, match=r"edge\.sigmaa") as err:
        load_preset(preset)
    assert str(preset) in str(err.value)
    with pytest.raises(ParameterError, match="'bogus'"):
        load_preset(write(tmp_path, "bogus = 1\n", "q.toml"))


def test_a_stage_that_is_not_a_table_is_refused():
    with pytest.raises(ParameterError, match=r"\[edge\] must be a table"):
        from_dict({"edge": 0.1})


def test_flat_view_has_one_entry_per_field_and_reads_back():
    p = FitParams()
    flat = p.flat()
    assert list(flat) == list(field_specs())
    assert p.with_overrides(flat) == p


# -- values -----------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("key", "raw", "match"),
    [
        ("sigma", "0", "outside"),
        ("sigma", 11.0, "outside"),
        ("flow.max_steps", "-1", "outside"),
        ("sigma", "nan", "not finite"),
        ("sigma", "inf", "not finite"),
        ("sigma", "abc", "not a valid float"),
        ("sigma", True, "not a valid float"),
        ("flow.max_steps", "2.5", "not a valid int"),
        ("flow.max_steps", 2.5, "not a valid int"),
        ("flow.max_steps", True, "not a valid int"),
        ("edge.normalise", "maybe", "not a valid bool"),
        ("edge.normalise", 1, "not a valid bool"),
        ("distance.method", "fast", "expected one of exact, eikonal"),
        ("mode", "Default", "expected one of default, thesis"),
    ],
)
def test_values_outside_range_or_choices_raise_naming_key_and_value(key, raw, match):
    with pytest.raises(ParameterError, match=match) as err:
        FitParams().with_overrides({key: raw})
    assert resolve_key(key) in str(err.value)


@pytest.mark.parametrize(
    ("key", "raw", "value"),
    [
        ("sigma", "1e-3", 1e-3),  # the range's ends are allowed
        ("sigma", 10, 10.0),
        ("flow.max_steps", 4.0, 4),
        ("flow.max_steps", "7", 7),
        ("edge.normalise", "off", False),
        ("edge.normalise", " Yes ", True),
        ("template", "my mesh.vtu", "my mesh.vtu"),
    ],
)
def test_values_are_coerced_to_the_field_type(key, raw, value):
    got = FitParams().with_overrides({key: raw}).flat()[resolve_key(key)]
    assert got == value
    assert type(got) is type(value)


def test_every_field_documents_itself():
    for key, spec in field_specs().items():
        meta = spec.metadata
        assert meta["help"], key
        choices = meta["choices"]
        if choices:
            assert spec.default in choices, key
        if meta["min"] is not None:
            assert meta["min"] <= spec.default <= meta["max"], key


def test_parse_set():
    assert parse_set(["sigma=0.1", " p = 2 ", "template=a=b.vtu"]) == {
        "sigma": "0.1",
        "p": "2",
        "template": "a=b.vtu",
    }
    for bad in ("sigma", "=0.1", " =1"):
        with pytest.raises(ParameterError, match=repr(bad)):
            parse_set([bad])


# -- presets ----------------------------------------------------------------------------------


def test_toml_round_trip(tmp_path):
    params = FitParams().with_overrides(
        {
            "mode": "thesis",
            "template": 'C:\\meshes\\my "LV".vtu',  # backslashes and quotes survive
            "sigma": 0.0123456789,
            "volume_tol": 1e-5,
            "flow.max_steps": 17,
            "normalise": False,
            "distance.method": "eikonal",
        }
    )
    preset = write(tmp_path, to_toml(params, description='a "test" preset'))
    assert load_preset(preset) == params


def test_toml_writes_every_key(tmp_path):
    text = to_toml(FitParams())
    for key in field_specs():
        assert f"{key.split('.')[-1]} = " in text
    assert load_preset(write(tmp_path, text)) == FitParams()


def test_shipped_presets_load_by_path_and_by_name():
    shipped = presets()
    assert {"default", "quick", "thesis"} <= set(shipped)
    for name, path in shipped.items():
        by_path = load_preset(path)
        assert isinstance(by_path, FitParams)
        assert load_preset(name) == by_path
        assert resolve(name) == by_path


def test_thesis_preset_runs_the_thesis_mode():
    thesis = load_preset("thesis")
    assert thesis.mode == "thesis"
    assert thesis.placement.method == "none"  # the ball stays the unit ball
    assert thesis.snap.enabled is False


def test_default_preset_is_the_defaults_written_out():
    assert load_preset("default") == FitParams()


def test_missing_preset_names_the_shipped_ones(tmp_path):
    with pytest.raises(ParameterError, match="preset file not found") as err:
        load_preset(tmp_path / "nope.toml")
    for name in presets():
        assert name in str(err.value)


def test_a_shipped_name_wins_over_a_directory_of_that_name(tmp_path, monkeypatch):
    # ``--preset fine`` run where an output folder ``fine`` exists read the folder.
    monkeypatch.chdir(tmp_path)
    (tmp_path / "fine").mkdir()
    assert load_preset("fine") == load_preset(presets()["fine"])
    with pytest.raises(ParameterError, match="a directory, not a preset file") as err:
        load_preset(tmp_path / "fine")
    assert str(tmp_path / "fine") in str(err.value)


def test_invalid_toml_names_the_file(tmp_path):
    preset = write(tmp_path, "[edge\nsigma = \n")
    with pytest.raises(ParameterError, match="not a valid TOML preset") as err:
        load_preset(preset)
    assert str(preset) in str(err.value)


def test_stage_dataclasses_are_frozen():
    with pytest.raises(dataclasses.FrozenInstanceError):
        FitParams().edge.sigma = 1.0  # type: ignore[misc]
    assert EdgeMapParams().sigma == FitParams().edge.sigma
