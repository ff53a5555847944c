"""Triangle meshes on disk: PLY (binary), OBJ or GLB by file suffix, written atomically, read back unchanged."""

import os
from pathlib import Path

import numpy as np
import trimesh

from mosmap_common import DataError, atomic_path, existing_file

MESH_SUFFIXES = (".ply", ".obj", ".glb")


def _mesh_suffix(path: Path) -> str:
    suffix = path.suffix.lower()
    if suffix not in MESH_SUFFIXES:
        raise ValueError(f"{path}: mesh files must end in one of {MESH_SUFFIXES}")
    return suffix[1:]


def save_mesh(mesh: trimesh.Trimesh, path: str | os.PathLike) -> Path:
    """Write a mesh (vertices in metres) atomically as binary PLY, OBJ or GLB (by the suffix); returns the path."""
    path = Path(path)
    file_type = _mesh_suffix(path)
    with atomic_path(path) as tmp:
        mesh.export(tmp, file_type=file_type)
    return path


def mesh_from_arrays(vertices: np.ndarray, triangles: np.ndarray) -> trimesh.Trimesh:
    """A Trimesh from (V,3) vertices in metres and (T,3) vertex indices, kept as given (no merging)."""
    return trimesh.Trimesh(np.asarray(vertices, dtype=np.float64), np.asarray(triangles, dtype=np.int64), process=False)


def load_mesh(path: str | os.PathLike) -> trimesh.Trimesh:
    """Read a PLY or OBJ triangle mesh without merging or reordering vertices.

    A missing file, a file that is not a mesh, or one without triangles raises DataError naming it.
    """
    path = existing_file(path, "mesh")
    file_type = _mesh_suffix(path)
    try:
        mesh = trimesh.load(path, file_type=file_type, process=False, force="mesh")
    except Exception as error:  # trimesh raises many types for malformed files
        raise DataError(f"{path}: not a readable {file_type.upper()} mesh ({error})") from None
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
        raise DataError(f"{path}: holds no triangles (empty, or not a mesh file)")
    return mesh
