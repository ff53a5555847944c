import itertools
from pathlib import Path

import numpy as np
import open3d as o3d
import pytest
import trimesh

from mapping.mesh_metrics import accuracy, chamfer_distance
from mapping.tsdf import TSDFVolume
from tools.parity import compare_voxels, integrate_case

FIXTURES = sorted((Path(__file__).parent / "fixtures" / "vdbfusion").glob("*.npz"))


def _segment_meets_box(a: np.ndarray, b: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> bool:
    """Slab test: does the closed segment a-b touch the closed box [lo, hi]?"""
    t_enter, t_exit = 0.0, 1.0
    for axis in range(3):
        d = b[axis] - a[axis]
        if d == 0.0:
            if not lo[axis] <= a[axis] <= hi[axis]:
                return False
            continue
        ta, tb = sorted(((lo[axis] - a[axis]) / d, (hi[axis] - a[axis]) / d))
        t_enter, t_exit = max(t_enter, ta), min(t_exit, tb)
    return t_enter <= t_exit


def brute_force_tsdf(scans, voxel_size, sdf_trunc, space_carving):
    """VDBFusion's rules written out directly: every voxel whose box the ray segment touches, float64."""
    voxels = {}
    for points, origin in scans:
        for p in points:
            direction = (p - origin) / np.linalg.norm(p - origin)
            depth = np.linalg.norm(p - origin)
            a = origin + direction * (0.0 if space_carving else depth - sdf_trunc)
            b = origin + direction * (depth + sdf_trunc)
            lo = np.floor(np.minimum(a, b) / voxel_size).astype(int)
            hi = np.floor(np.maximum(a, b) / voxel_size).astype(int)
            for ijk in itertools.product(*(range(lo[i], hi[i] + 1) for i in range(3))):
                corner = np.array(ijk) * voxel_size
                if not _segment_meets_box(a, b, corner, corner + voxel_size):
                    continue
                centre = corner + voxel_size / 2
                sdf = np.sign(np.dot(centre - origin, p - centre)) * np.linalg.norm(p - centre)
                if sdf > -sdf_trunc:
                    tsdf, weight = voxels.get(ijk, (0.0, 0.0))
                    voxels[ijk] = ((tsdf * weight + min(sdf_trunc, sdf)) / (weight + 1), weight + 1)
    return voxels


def _random_scans(rng, n_scans, n_rays, depth_range):
    scans = []
    for _ in range(n_scans):
        origin = rng.uniform(-1, 1, 3) + 0.0123
        dirs = rng.normal(size=(n_rays, 3))
        dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
        scans.append((origin + dirs * rng.uniform(*depth_range, (n_rays, 1)), origin))
    return scans


@pytest.mark.parametrize("space_carving", [False, True])
def test_rays_match_brute_force_rules(space_carving):
    rng = np.random.default_rng(3)
    # Rays end in a small region so that voxels are hit by several rays and scans (running mean, weights).
    scans = []
    for points, origin in _random_scans(rng, 3, 12, (1.0, 2.5)):
        scans.append((0.3 * (points - origin) + np.array([2.0, 1.0, 0.5]) + 0.01, origin))
    volume = TSDFVolume(0.1, 0.3, space_carving=space_carving)
    for points, origin in scans:
        volume.integrate(points, origin)
    ijk, tsdf, weight = volume.voxels()
    expected = brute_force_tsdf(scans, volume.voxel_size, volume.sdf_trunc, space_carving)
    assert set(map(tuple, ijk.tolist())) == set(expected)
    want = np.array([expected[tuple(v)] for v in ijk.tolist()])
    assert weight.max() > 1
    np.testing.assert_array_equal(weight, want[:, 1])
    np.testing.assert_allclose(tsdf, want[:, 0], atol=1e-6)


def test_result_is_identical_for_any_thread_count():
    rng = np.random.default_rng(5)
    scans = _random_scans(rng, 4, 3000, (2.0, 30.0))
    volumes = [TSDFVolume(0.1, 0.3, threads=n) for n in (1, 2, 3)]
    for volume in volumes:
        for points, origin in scans:
            volume.integrate(points, origin)
    reference = volumes[0].voxels()
    assert len(reference[0]) > 10_000
    for volume in volumes[1:]:
        for got, want in zip(volume.voxels(), reference, strict=True):
            np.testing.assert_array_equal(got, want)


@pytest.mark.parametrize("threads", [1, 2])
def test_growing_tables_and_pools_mid_scan_changes_nothing(monkeypatch, threads):
    """Tiny initial tables and pools make the kernels pause and resume many times within a scan."""
    rng = np.random.default_rng(8)
    scans = _random_scans(rng, 2, 2000, (2.0, 30.0))
    reference = TSDFVolume(0.1, 0.3)
    for points, origin in scans:
        reference.integrate(points, origin)
    monkeypatch.setattr("mapping.tsdf.volume._INITIAL_SLOTS", 16)
    monkeypatch.setattr("mapping.tsdf.volume._INITIAL_BLOCKS", 4)
    monkeypatch.setattr("mapping.tsdf.volume._MAX_RECORDS", 5000)
    grown = TSDFVolume(0.1, 0.3, threads=threads)
    for points, origin in scans:
        grown.integrate(points, origin)
    assert grown.n_blocks == reference.n_blocks > 1000
    for got, want in zip(grown.voxels(), reference.voxels(), strict=True):
        np.testing.assert_array_equal(got, want)


def test_tsdf_is_truncated_and_signed_along_the_ray():
    volume = TSDFVolume(0.1, 0.3)
    volume.integrate(np.array([[5.03, 0.02, 0.04]]), np.array([0.0, 0.02, 0.04]))
    ijk, tsdf, weight = volume.voxels()
    centres_x = (ijk[:, 0] + 0.5) * volume.voxel_size
    assert np.all(np.abs(tsdf) <= volume.sdf_trunc + 1e-7) and np.all(weight == 1)
    assert np.all(tsdf[centres_x < 5.03] > 0) and np.all(tsdf[centres_x > 5.03] < 0)
    assert centres_x.min() > 5.03 - 0.3 - 0.1 and centres_x.max() < 5.03 + 0.3 + 0.1


@pytest.mark.parametrize("fixture", FIXTURES, ids=[f.stem for f in FIXTURES])
def test_matches_vdbfusion_golden_fixture(fixture):
    case = dict(np.load(fixture))
    volume = integrate_case(case)
    stats = compare_voxels(volume.voxels(), (case["ijk"], case["tsdf"], case["weight"]))
    assert stats["shared"] >= 0.999, stats
    assert stats["tsdf_abs_diff_mean_m"] < 1e-4, stats
    for i, min_weight in enumerate(case["min_weights"]):
        reference = trimesh.Trimesh(case[f"mesh{i}_vertices"], case[f"mesh{i}_faces"], process=False)
        mesh = volume.extract_mesh(float(min_weight))
        assert abs(len(mesh.faces) - len(reference.faces)) <= 0.001 * len(reference.faces)
        assert chamfer_distance(mesh, reference, n_samples=50_000) < 1e-3


def test_fixtures_exist_for_real_simulated_and_carving_cases():
    names = {f.stem for f in FIXTURES}
    assert {"kitti00_3scans", "kitti00_space_carving", "sim_hdl64_4scans"} <= names


def _scan_from_inside(mesh: o3d.t.geometry.TriangleMesh, origin: np.ndarray, n_rays: int) -> np.ndarray:
    """Ray-cast a closed mesh from a point inside it: (n_rays, 3) hit points, Fibonacci-sphere directions."""
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(mesh)
    k = np.arange(n_rays) + 0.5
    polar, azimuth = np.arccos(1 - 2 * k / n_rays), np.pi * (1 + 5**0.5) * k
    dirs = np.stack([np.cos(azimuth) * np.sin(polar), np.sin(azimuth) * np.sin(polar), np.cos(polar)], 1)
    rays = np.hstack([np.broadcast_to(origin, dirs.shape), dirs]).astype(np.float32)
    t_hit = scene.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy().astype(np.float64)
    assert np.isfinite(t_hit).all()
    return origin + dirs * t_hit[:, None]


@pytest.mark.parametrize("shape", ["sphere", "box"])
def test_closed_surface_seen_from_inside_gives_closed_mesh(shape):
    centre = np.array([0.013, 0.027, 0.041])
    if shape == "sphere":
        legacy = o3d.geometry.TriangleMesh.create_sphere(radius=2.0, resolution=60)
    else:
        legacy = o3d.geometry.TriangleMesh.create_box(3.0, 2.5, 2.0).translate((-1.5, -1.25, -1.0))
    legacy.translate(centre)
    truth = trimesh.Trimesh(np.asarray(legacy.vertices), np.asarray(legacy.triangles), process=False)
    points = _scan_from_inside(o3d.t.geometry.TriangleMesh.from_legacy(legacy), centre + 0.1, 60_000)
    volume = TSDFVolume(0.1, 0.3)
    volume.integrate(points, centre + 0.1)
    mesh = volume.extract_mesh()
    assert mesh.is_watertight
    assert accuracy(mesh, truth, n_samples=20_000)["mean_m"] < 0.02
    assert abs(mesh.area - truth.area) < 0.05 * truth.area
    # Normals point back to the sensor, out of the observed free space (VDBFusion's winding).
    to_sensor = (centre + 0.1) - mesh.triangles_center
    assert np.mean(np.sum(mesh.face_normals * to_sensor, 1) > 0) > 0.99


def test_memory_grows_with_surface_not_bounding_box():
    """Two small wall patches cost twice one patch, however far apart they are (no dense grid between)."""
    rng = np.random.default_rng(0)

    def patch(corner):
        yz = rng.uniform(0, 2, (4000, 2))
        points = np.column_stack([np.full(len(yz), 5.0), yz + 0.013]) + corner
        return points, corner + np.array([0.0, 1.0, 1.0])

    one = TSDFVolume(0.1, 0.3)
    one.integrate(*patch(np.zeros(3)))
    for far in (np.array([40.0, 30.0, 8.0]), np.array([4000.0, 3000.0, 800.0])):
        two = TSDFVolume(0.1, 0.3)
        for corner in (np.zeros(3), far):
            two.integrate(*patch(corner))
        assert two.n_blocks <= 2 * one.n_blocks + 8


def test_input_errors_are_clear():
    volume = TSDFVolume(0.1, 0.3)
    with pytest.raises(ValueError, match=r"shape \(N, 3\)"):
        volume.integrate(np.zeros((5, 2)), np.zeros(3))
    with pytest.raises(ValueError, match="origin"):
        volume.integrate(np.ones((5, 3)), np.zeros(2))
    with pytest.raises(ValueError, match="finite"):
        volume.integrate(np.full((5, 3), np.nan), np.zeros(3))
    with pytest.raises(ValueError, match="index range"):
        volume.integrate(np.full((1, 3), 1e7), np.zeros(3))
    with pytest.raises(ValueError, match="positive"):
        TSDFVolume(0.0, 0.3)
    with pytest.raises(ValueError, match="threads"):
        TSDFVolume(0.1, 0.3, threads=0)


def test_pose_origin_and_empty_scan():
    points = np.array([[3.05, 0.52, 0.23], [2.91, -0.48, 0.11]])
    pose = np.eye(4)
    pose[:3, 3] = [0.01, 0.02, 0.03]
    a, b = TSDFVolume(0.1, 0.3), TSDFVolume(0.1, 0.3)
    a.integrate(points, pose)
    b.integrate(points, pose[:3, 3])
    b.integrate(np.zeros((0, 3)), pose[:3, 3])
    for x, y in zip(a.voxels(), b.voxels(), strict=True):
        np.testing.assert_array_equal(x, y)
    assert len(TSDFVolume(0.1, 0.3).extract_mesh().faces) == 0


def test_a_volume_without_a_meshable_cube_gives_an_empty_mesh():
    volume = TSDFVolume(0.1, 0.3)
    volume.integrate(np.array([[3.05, 0.52, 0.23], [2.91, -0.48, 0.11]]), np.zeros(3))
    assert len(volume.voxels()[0]) > 0
    assert len(volume.extract_mesh(min_weight=5.0).faces) == 0
    assert len(volume.extract_mesh(min_weight=1.0).faces) == 0  # two rays: no cube with all 8 corners seen
