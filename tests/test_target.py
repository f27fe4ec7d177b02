"""The fit's target: the LV extracted by face range, capped and tagged -- and refused when it
cannot be one closed ventricle."""

from __future__ import annotations

import json

import numpy as np
import pytest

from lvstudio.engine.errors import InputError
from lvstudio.engine.surface import WALL
from lvstudio.engine.surface_io import read_surface
from lvstudio.engine.target import make_target
from lvstudio.engine.topology import surface_report


def check_closed_and_tagged(target) -> None:
    surf = target.surface
    report = surface_report(surf)
    assert report.watertight
    assert report.n_components == 1
    assert target.volume > 0  # outward oriented
    assert target.volume == pytest.approx(surf.signed_volume, rel=1e-12)
    assert target.length_scale == pytest.approx((6 * target.volume / np.pi) ** (1 / 3))
    assert set(np.unique(surf.face_tags)) == set(target.markers)
    json.dumps(target.describe())  # JSON-ready for the report


def test_ct_lv_is_closed_already(ct_target, ct_sample):
    check_closed_and_tagged(ct_target)
    assert ct_target.caps == ()
    assert ct_target.markers == {WALL: "wall"}
    assert ct_target.surface.n_faces == 19553 - 13036 + 1
    assert ct_target.selection == ct_sample.faces
    assert (ct_target.surface.face_tags == WALL).all()


def test_phantom_lv_gets_mitral_and_aortic_caps(phantom_target, phantom_sample):
    check_closed_and_tagged(phantom_target)
    n_wall = 3968 - 1307 + 1
    surf = phantom_target.surface
    assert phantom_target.selection == phantom_sample.faces
    assert sorted(c.name for c in phantom_target.caps) == ["aortic", "mitral"]
    assert phantom_target.markers == {WALL: "wall"} | {c.tag: c.name for c in phantom_target.caps}
    # The wall's faces come first, unchanged in number; each cap adds its own, tagged.
    assert (surf.face_tags[:n_wall] == WALL).all()
    assert surf.n_faces == n_wall + sum(c.n_new_faces for c in phantom_target.caps)
    for cap in phantom_target.caps:
        assert (surf.face_tags == cap.tag).sum() == cap.n_new_faces
        # The rim is where cap and wall meet: every loop vertex touches both.
        for tag in (WALL, cap.tag):
            on = np.unique(surf.faces[surf.face_tags == tag])
            assert np.isin(cap.loop, on).all()
    # The mitral orifice is the larger one (naming by size).
    by_name = {c.name: c for c in phantom_target.caps}
    assert by_name["mitral"].perimeter > by_name["aortic"].perimeter


def test_two_separate_parts_are_refused_naming_the_selection(ct_sample):
    surface = read_surface(ct_sample.path)
    two = "13036-19553,26072-32589"  # LV and RV blood pools, both closed
    with pytest.raises(InputError, match="2 separate surfaces") as err:
        make_target(surface, faces=two)
    assert str(ct_sample.path) in str(err.value)
    assert two in str(err.value)


def _bowtie(surface, faces: range) -> tuple[int, int]:
    """Two faces of ``faces`` that share one vertex and no edge."""
    f = surface.faces[faces.start : faces.stop]
    v = f[0, 0]
    fan = np.flatnonzero((f == v).any(axis=1))
    for j in fan[1:]:
        if len(np.intersect1d(f[fan[0]], f[j])) == 1:
            return faces.start + int(fan[0]), faces.start + int(j)
    raise AssertionError("no bowtie in the fan")


def test_a_selection_that_cannot_be_capped_is_refused_naming_the_file(ct_sample):
    surface = read_surface(ct_sample.path)
    a, b = _bowtie(surface, range(13036, 19554))
    with pytest.raises(InputError, match="non-manifold") as err:
        make_target(surface, faces=[a, b])
    assert str(ct_sample.path) in str(err.value)


def test_the_whole_surface_is_used_when_nothing_is_selected(phantom_target):
    again = make_target(phantom_target.surface)
    assert again.selection == ""
    assert again.caps == ()  # closed already
    assert again.volume == pytest.approx(phantom_target.volume, rel=1e-12)
