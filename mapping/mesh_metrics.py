"""Mesh quality against a reference surface: accuracy, completeness, Chamfer distance, and ghost area.

All distances are Euclidean in metres, point to surface (Open3D's RaycastingScene, exact to the
triangles); surfaces are compared through area-weighted random samples drawn with a fixed seed, so
every figure is deterministic for given inputs.
"""

import numpy as np
import trimesh
from scipy.spatial import cKDTree

COMPLETENESS_RADIUS_M = 0.10
GHOST_RADIUS_M = 0.20
DEFAULT_SAMPLES = 100_000


def sample_surface(mesh: trimesh.Trimesh, n: int = DEFAULT_SAMPLES, seed: int = 0) -> np.ndarray:
    """n points (n,3) metres drawn uniformly by area from the mesh's triangles, reproducibly for a seed and the same
    triangles in any order (the mesher's threads order them differently from run to run)."""
    if len(mesh.faces) == 0 or mesh.area <= 0:
        raise ValueError("cannot sample a mesh without triangle area")
    canonical = trimesh.Trimesh(mesh.vertices, canonical_faces(mesh), process=False)
    points, _ = trimesh.sample.sample_surface(canonical, n, seed=seed)
    return np.asarray(points, np.float64)


def canonical_faces(mesh: trimesh.Trimesh) -> np.ndarray:
    """(F,3) the mesh's faces, each rolled to start at its lexicographically smallest corner (orientation kept),
    sorted by their corners' coordinates: an order that does not depend on how the mesher listed them."""

    def before(a, b):
        x, y = (a[:, 0] < b[:, 0]), (a[:, 0] == b[:, 0])
        return x | (y & ((a[:, 1] < b[:, 1]) | ((a[:, 1] == b[:, 1]) & (a[:, 2] < b[:, 2]))))

    corners = mesh.vertices[mesh.faces]
    c0, c1, c2 = corners[:, 0], corners[:, 1], corners[:, 2]
    first = np.where(before(c0, c1) & before(c0, c2), 0, np.where(before(c1, c2), 1, 2))
    faces = np.take_along_axis(mesh.faces, (first[:, None] + np.arange(3)) % 3, axis=1)
    corners = mesh.vertices[faces].reshape(len(faces), 9)
    return faces[np.lexsort(corners.T[::-1])]


def distance_to_surface(points: np.ndarray, mesh: trimesh.Trimesh) -> np.ndarray:
    """Distance (N,) metres from each point (N,3) to the nearest point on the mesh's triangles."""
    import open3d as o3d

    if len(mesh.faces) == 0:
        return np.full(len(points), np.inf)
    scene = o3d.t.geometry.RaycastingScene()
    # Distances are computed in float32: centre both sides to keep precision far from the world origin.
    centre = mesh.vertices.mean(0)
    scene.add_triangles(
        o3d.core.Tensor((mesh.vertices - centre).astype(np.float32)), o3d.core.Tensor(mesh.faces.astype(np.uint32))
    )
    query = o3d.core.Tensor((np.asarray(points, np.float64) - centre).astype(np.float32))
    return scene.compute_distance(query).numpy().astype(np.float64)


def accuracy(
    mesh: trimesh.Trimesh, reference: trimesh.Trimesh, n_samples: int = DEFAULT_SAMPLES, seed: int = 0
) -> dict[str, float]:
    """How close the mesh lies to the reference surface: mean and 95th percentile distance (metres)
    from samples of `mesh` to `reference`."""
    d = distance_to_surface(sample_surface(mesh, n_samples, seed), reference)
    return {"mean_m": float(d.mean()), "p95_m": float(np.percentile(d, 95))}


def completeness(
    mesh: trimesh.Trimesh,
    reference: trimesh.Trimesh,
    radius: float = COMPLETENESS_RADIUS_M,
    n_samples: int = DEFAULT_SAMPLES,
    seed: int = 0,
) -> float:
    """Fraction of the reference surface (by area, via samples) within `radius` metres of the mesh."""
    d = distance_to_surface(sample_surface(reference, n_samples, seed), mesh)
    return float(np.mean(d <= radius))


def chamfer_distance(
    mesh_a: trimesh.Trimesh, mesh_b: trimesh.Trimesh, n_samples: int = DEFAULT_SAMPLES, seed: int = 0
) -> float:
    """Symmetric Chamfer distance in metres: the mean of the two mean sample-to-surface distances."""
    a_to_b = distance_to_surface(sample_surface(mesh_a, n_samples, seed), mesh_b)
    b_to_a = distance_to_surface(sample_surface(mesh_b, n_samples, seed + 1), mesh_a)
    return float(0.5 * (a_to_b.mean() + b_to_a.mean()))


def ghost_area(
    mesh: trimesh.Trimesh, moving_points: np.ndarray, static_points: np.ndarray, radius: float = GHOST_RADIUS_M
) -> float:
    """Mesh area (square metres) left by moving objects: triangles whose centroid lies within `radius`
    metres of a moving point (M,3) and farther than `radius` from every static point (S,3).

    Triangles are counted whole, so the figure is exact for meshes whose triangles are small against
    `radius` (TSDF meshes: a voxel or less).
    """
    if len(mesh.faces) == 0 or len(moving_points) == 0:
        return 0.0
    centroids = mesh.triangles_center
    near_moving = np.isfinite(
        cKDTree(np.asarray(moving_points, np.float64)).query(centroids, distance_upper_bound=radius)[0]
    )
    if len(static_points):
        near_static = np.isfinite(
            cKDTree(np.asarray(static_points, np.float64)).query(centroids, distance_upper_bound=radius)[0]
        )
    else:
        near_static = np.zeros(len(centroids), bool)
    return float(mesh.area_faces[near_moving & ~near_static].sum())
