import numpy as np
import pytest
import trimesh

from mapping.mesh_metrics import (
    accuracy,
    chamfer_distance,
    completeness,
    distance_to_surface,
    ghost_area,
    sample_surface,
)


def _rectangle(origin, u, v, n=20):
    """A flat rectangle origin + [0,1]u + [0,1]v, split into 2 n^2 triangles (metres)."""
    s = np.linspace(0, 1, n + 1)
    a, b = np.meshgrid(s, s, indexing="ij")
    vertices = np.asarray(origin) + a.reshape(-1, 1) * np.asarray(u) + b.reshape(-1, 1) * np.asarray(v)
    idx = np.arange((n + 1) ** 2).reshape(n + 1, n + 1)
    q = np.stack([idx[:-1, :-1].ravel(), idx[1:, :-1].ravel(), idx[1:, 1:].ravel(), idx[:-1, 1:].ravel()], 1)
    faces = np.concatenate([q[:, [0, 1, 2]], q[:, [0, 2, 3]]])
    return trimesh.Trimesh(vertices, faces, process=False)


def _plane(z=0.0, size=10.0):
    return _rectangle([0, 0, z], [size, 0, 0], [0, size, 0])


def test_plane_against_shifted_plane():
    shifted = _plane(z=0.05)
    result = accuracy(shifted, _plane(), n_samples=20_000)
    assert result["mean_m"] == pytest.approx(0.05, abs=1e-5)
    assert result["p95_m"] == pytest.approx(0.05, abs=1e-5)
    assert chamfer_distance(shifted, _plane(), n_samples=20_000) == pytest.approx(0.05, abs=1e-5)
    assert completeness(shifted, _plane(), n_samples=20_000) == 1.0
    assert completeness(_plane(z=0.2), _plane(), n_samples=20_000) == 0.0


def test_completeness_is_the_covered_fraction_of_the_reference():
    half = _rectangle([0, 0, 0.02], [5, 0, 0], [0, 10, 0])
    # Samples within 10 cm of the half-plane: x < 5 plus a 10 cm strip beyond its edge.
    assert completeness(half, _plane(), n_samples=50_000) == pytest.approx(
        0.5 + np.sqrt(0.1**2 - 0.02**2) / 10, abs=0.01
    )


def test_sphere_against_larger_sphere():
    inner = trimesh.creation.icosphere(subdivisions=5, radius=1.0)
    outer = trimesh.creation.icosphere(subdivisions=5, radius=1.05)
    points = sample_surface(inner, 20_000)
    d = distance_to_surface(points, outer)
    assert np.all(d > 0.045) and np.all(d < 0.0505)
    assert accuracy(inner, outer, n_samples=20_000)["mean_m"] == pytest.approx(0.05, abs=1.5e-3)


def test_sampling_is_deterministic_per_seed_and_triangle_order():
    mesh = trimesh.creation.icosphere(subdivisions=3)
    np.testing.assert_array_equal(sample_surface(mesh, 1000, seed=7), sample_surface(mesh, 1000, seed=7))
    assert not np.array_equal(sample_surface(mesh, 1000, seed=7), sample_surface(mesh, 1000, seed=8))
    assert chamfer_distance(mesh, mesh, n_samples=5000) < 1e-6
    shuffled = np.roll(mesh.faces[np.random.default_rng(0).permutation(len(mesh.faces))], 1, axis=1)
    same = trimesh.Trimesh(mesh.vertices, shuffled, process=False)  # the mesher's threads order faces as they like
    np.testing.assert_array_equal(sample_surface(same, 1000, seed=7), sample_surface(mesh, 1000, seed=7))


def test_ghost_area_counts_surface_only_moving_points_explain():
    rng = np.random.default_rng(1)
    ground = _plane(size=10.0)
    ghost = _rectangle([4, 3, 1.0], [0, 2, 0], [0, 0, 1], n=40)
    parked = _rectangle([7, 3, 1.0], [0, 2, 0], [0, 0, 1], n=40)
    mesh = trimesh.util.concatenate([ground, ghost, parked])
    static = np.concatenate([sample_surface(ground, 20_000, seed=2), sample_surface(parked, 5_000, seed=3)])
    # A car drove through both places; at the parked car's spot static points explain the surface too.
    moving = np.concatenate([sample_surface(ghost, 5_000, seed=4), sample_surface(parked, 5_000, seed=5)])
    moving += rng.normal(scale=0.02, size=moving.shape)
    assert ghost_area(mesh, moving, static) == pytest.approx(2.0, rel=0.02)
    assert ghost_area(mesh, moving[:0], static) == 0.0
    assert ghost_area(mesh, moving, static[:0]) == pytest.approx(4.0, rel=0.02)


def test_sampling_an_empty_mesh_is_an_error():
    with pytest.raises(ValueError, match="triangle area"):
        sample_surface(trimesh.Trimesh(np.zeros((0, 3)), np.zeros((0, 3), int)), 10)
