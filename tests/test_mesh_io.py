"""Mesh files: PLY/OBJ round trips, atomic writes, and clear errors for files that are not meshes."""

import numpy as np
import pytest
import trimesh

from mapping.io.mesh_io import load_mesh, mesh_from_arrays, save_mesh
from mosmap_common import DataError


@pytest.mark.parametrize("suffix", [".ply", ".obj"])
def test_mesh_round_trip(tmp_path, suffix):
    mesh = trimesh.creation.icosphere(subdivisions=2, radius=1.5)
    path = save_mesh(mesh, tmp_path / f"map{suffix}")
    loaded = load_mesh(path)
    np.testing.assert_allclose(loaded.vertices, mesh.vertices, atol=1e-6)
    np.testing.assert_array_equal(loaded.faces, mesh.faces)
    assert [p.name for p in tmp_path.iterdir()] == [f"map{suffix}"]


def test_arrays_are_kept_as_given(tmp_path):
    vertices = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 0]], dtype=np.float64)
    triangles = np.array([[0, 1, 2], [3, 2, 1]])
    loaded = load_mesh(save_mesh(mesh_from_arrays(vertices, triangles), tmp_path / "m.ply"))
    np.testing.assert_array_equal(loaded.vertices, vertices)
    np.testing.assert_array_equal(loaded.faces, triangles)


def test_save_mesh_rejects_unknown_format(tmp_path):
    with pytest.raises(ValueError, match="map.stl"):
        save_mesh(trimesh.creation.box(), tmp_path / "map.stl")


def test_missing_file_is_named(tmp_path):
    with pytest.raises(DataError, match="absent.ply: mesh file not found"):
        load_mesh(tmp_path / "absent.ply")


@pytest.mark.parametrize("name", ["garbage.ply", "garbage.obj"])
def test_files_that_are_not_meshes_are_named(tmp_path, name):
    path = tmp_path / name
    path.write_bytes(b"this is no mesh\n\x00\x01")
    with pytest.raises(DataError, match=name):
        load_mesh(path)
