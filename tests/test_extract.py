"""Extraction by face ranges and labels: Algorithm 3 of the thesis, generalised."""

import numpy as np
import pytest

from lvstudio.engine.errors import InputError
from lvstudio.engine.extract import extract_faces
from lvstudio.engine.surface import Surface


def algorithm3(points, cells, first, last):
    """Literal port of the thesis's Algorithm 3 (cells with index in first..last)."""
    verts = {}
    new_verts = {}
    new_cells = {}
    old_cells = {}
    local_id = 0
    local_cell = 0
    for index, cell in enumerate(cells.tolist()):
        if first <= index <= last:
            new_cells[local_cell] = [0, 0, 0]
            old_cells[index] = [0, 0, 0]
            for j, global_id in enumerate(cell):
                if global_id not in verts:
                    verts[global_id] = local_id
                    new_verts[local_id] = points[global_id]
                    local_id += 1
                old_cells[index][j] = global_id
                new_cells[local_cell][j] = verts[global_id]
            local_cell += 1
    pts = np.array([new_verts[k] for k in range(len(new_verts))])
    tris = np.array([new_cells[k] for k in range(len(new_cells))])
    return pts, tris, verts


@pytest.fixture(scope="module")
def soup():
    """A random triangle surface (connectivity need not be manifold for extraction)."""
    rng = np.random.default_rng(7)
    points = rng.normal(size=(300, 3))
    faces = np.array([rng.choice(300, 3, replace=False) for _ in range(900)])
    return Surface(points, faces, labels=np.repeat([4, 7, 9], 300), path="soup.off")


def test_matches_algorithm3_literally(soup):
    ext = extract_faces(soup, "150-620")
    pts, tris, verts = algorithm3(soup.points, soup.faces, 150, 620)
    np.testing.assert_array_equal(ext.surface.points, pts)
    np.testing.assert_array_equal(ext.surface.faces, tris)
    inverse = {new: old for old, new in verts.items()}
    np.testing.assert_array_equal(ext.vertex_map, [inverse[i] for i in range(len(inverse))])


def test_faces_map_back_to_the_original_coordinates(soup):
    ext = extract_faces(soup, "0-99,400-449,899")
    sub = ext.surface
    np.testing.assert_array_equal(ext.face_map, np.r_[0:100, 400:450, 899])
    np.testing.assert_array_equal(sub.points[sub.faces], soup.points[soup.faces[ext.face_map]])
    np.testing.assert_array_equal(ext.vertex_map[sub.faces], soup.faces[ext.face_map])
    # Compact: every new vertex is used, each original vertex appears once.
    assert np.unique(sub.faces).size == sub.n_points == np.unique(ext.vertex_map).size
    np.testing.assert_array_equal(sub.labels, soup.labels[ext.face_map])
    assert sub.path == "soup.off"
    assert ext.ranges == "0-99,400-449,899"
    assert ext.selection == "faces 0-99,400-449,899"


def test_vertices_numbered_in_order_of_first_use():
    s = Surface(np.eye(3).repeat(2, axis=0), [[5, 4, 3], [0, 1, 2], [3, 1, 5]])
    ext = extract_faces(s, [2, 0])
    np.testing.assert_array_equal(ext.vertex_map, [5, 4, 3, 1])
    np.testing.assert_array_equal(ext.surface.faces, [[0, 1, 2], [2, 3, 0]])


def test_split_polygons_are_selected_whole():
    # File faces: 0 = quad (two triangles), 1 = triangle, 2 = pentagon (three triangles).
    pts = np.random.default_rng(0).normal(size=(12, 3))
    faces = [[0, 1, 2], [0, 2, 3], [4, 5, 6], [7, 8, 9], [7, 9, 10], [7, 10, 11]]
    s = Surface(pts, faces, face_source=[0, 0, 1, 2, 2, 2])
    ext = extract_faces(s, "0,2")
    np.testing.assert_array_equal(ext.face_map, [0, 1, 3, 4, 5])
    np.testing.assert_array_equal(ext.source_faces, [0, 2])
    np.testing.assert_array_equal(ext.surface.face_source, [0, 0, 1, 1, 1])
    assert extract_faces(s, "3", one_based=True).face_map.tolist() == [3, 4, 5]
    with pytest.raises(InputError, match="the file has 3 faces"):
        extract_faces(s, "3")


def test_select_by_labels(soup):
    ext = extract_faces(soup, labels=[9, 4])
    np.testing.assert_array_equal(ext.face_map, np.r_[0:300, 600:900])
    assert ext.selection == "labels 4,9"
    with pytest.raises(
        InputError, match=r"soup.off: no faces carry label\(s\) \[5\]; .*\[4, 7, 9\]"
    ):
        extract_faces(soup, labels=[4, 5])


def test_labels_need_a_labelled_file(soup):
    plain = soup.replace(labels=None)
    with pytest.raises(InputError, match=r"soup\.off: the file has no face labels"):
        extract_faces(plain, labels=[1])


def test_index_arrays_and_their_errors(soup):
    ext = extract_faces(soup, np.array([10, 3, 3, 4]))
    np.testing.assert_array_equal(ext.face_map, [3, 4, 10])
    assert ext.selection == "faces 3-4,10"
    assert extract_faces(soup, [1, 900], one_based=True).face_map.tolist() == [0, 899]
    with pytest.raises(InputError, match=r"face index 900 is out of range; the file has 900 faces"):
        extract_faces(soup, [0, 900])
    with pytest.raises(InputError, match="integers"):
        extract_faces(soup, np.array([1.5]))
    with pytest.raises(InputError, match="exactly one"):
        extract_faces(soup)
    with pytest.raises(InputError, match="exactly one"):
        extract_faces(soup, "1", labels=[4])
    with pytest.raises(InputError, match="reversed"):
        extract_faces(soup, "20-10")


def test_input_is_not_modified(soup):
    before = soup.faces.copy()
    extract_faces(soup, "0-10")
    np.testing.assert_array_equal(soup.faces, before)
