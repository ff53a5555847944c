"""KITTI and TUM pose files and PLY point clouds: round trips and malformed input."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from mapping.io.ply import read_ply_points, write_ply_chunks, write_ply_points
from mapping.io.poses import read_kitti_poses, read_tum_poses, write_kitti_poses, write_tum_poses
from mosmap_common import DataError


def random_poses(count: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    poses = np.tile(np.eye(4), (count, 1, 1))
    poses[:, :3, :3] = Rotation.from_rotvec(rng.normal(0, 1.0, (count, 3))).as_matrix()
    poses[:, :3, 3] = rng.normal(0, 100, (count, 3))
    return poses


def test_kitti_poses_round_trip(tmp_path):
    poses = random_poses(20)
    write_kitti_poses(tmp_path / "00.txt", poses)
    assert len((tmp_path / "00.txt").read_text().splitlines()[0].split(" ")) == 12
    np.testing.assert_allclose(read_kitti_poses(tmp_path / "00.txt"), poses, atol=1e-7)


def test_tum_poses_round_trip(tmp_path):
    poses = random_poses(20, seed=1)
    times = 1e9 + np.arange(20) * 0.1
    write_tum_poses(tmp_path / "traj.tum", poses, times)
    back_times, back_poses = read_tum_poses(tmp_path / "traj.tum")
    np.testing.assert_allclose(back_times, times, atol=1e-6)
    np.testing.assert_allclose(back_poses, poses, atol=1e-7)


def test_tum_line_order_is_t_xyz_then_xyzw_quaternion(tmp_path):
    (tmp_path / "t.txt").write_text("# comment\n1.5 1 2 3 0 0 0.7071067811865476 0.7071067811865476\n")
    times, poses = read_tum_poses(tmp_path / "t.txt")
    assert times[0] == 1.5
    np.testing.assert_allclose(poses[0, :3, 3], [1, 2, 3])
    np.testing.assert_allclose(poses[0, :3, :3] @ [1, 0, 0], [0, 1, 0], atol=1e-12)


@pytest.mark.parametrize(
    ("text", "problem"),
    [
        ("1 0 0 0 0 1 0 0 0 0 1 0\n1 0 0 0 0 1 0 0 0 0 1\n", r"p\.txt:2: expected 12 numbers"),
        ("1 0 0 0 0 1 0 0 0 0 1 0\n\n1 0 0 x 0 1 0 0 0 0 1 0\n", r"p\.txt:3: .*not a number"),
        ("1 0 0 nan 0 1 0 0 0 0 1 0\n", r"p\.txt:1: .*NaN or inf"),
    ],
)
def test_malformed_kitti_pose_line_names_file_and_line(tmp_path, text, problem):
    (tmp_path / "p.txt").write_text(text)
    with pytest.raises(DataError, match=problem):
        read_kitti_poses(tmp_path / "p.txt")


def test_malformed_tum_lines_name_file_and_line(tmp_path):
    (tmp_path / "p.txt").write_text("0 0 0 0 0 0 0 1\n0.1 0 0 0 0 0 0\n")
    with pytest.raises(DataError, match=r"p\.txt:2: expected 8 numbers"):
        read_tum_poses(tmp_path / "p.txt")
    (tmp_path / "p.txt").write_text("0 0 0 0 0 0 0 0\n")
    with pytest.raises(DataError, match=r"p\.txt:1: .*zero quaternion"):
        read_tum_poses(tmp_path / "p.txt")


def test_missing_pose_file_is_an_error(tmp_path):
    with pytest.raises(DataError, match=r"missing\.txt: KITTI pose file not found"):
        read_kitti_poses(tmp_path / "missing.txt")


def test_ply_round_trip_with_colors(tmp_path):
    points = np.random.default_rng(0).normal(size=(500, 3)) * 30
    colors = np.random.default_rng(1).integers(0, 256, (500, 3)).astype(np.uint8)
    write_ply_points(tmp_path / "c.ply", points, colors)
    np.testing.assert_allclose(read_ply_points(tmp_path / "c.ply"), points)
    import open3d as o3d

    back_colors = np.asarray(o3d.io.read_point_cloud(str(tmp_path / "c.ply")).colors)
    np.testing.assert_allclose(back_colors * 255, colors, atol=0.51)


def test_a_ply_written_chunk_by_chunk_reads_back_whole_and_empty_works(tmp_path):
    chunks = [np.random.default_rng(k).normal(size=(n, 3)) * 50 for k, n in enumerate((300, 0, 1, 4000))]
    assert write_ply_chunks(tmp_path / "chunks.ply", iter(chunks)) == 4301
    np.testing.assert_array_equal(read_ply_points(tmp_path / "chunks.ply"), np.concatenate(chunks))
    assert write_ply_chunks(tmp_path / "empty.ply", []) == 0
    assert len(read_ply_points(tmp_path / "empty.ply")) == 0
    assert sorted(p.name for p in tmp_path.iterdir()) == ["chunks.ply", "empty.ply"]  # no temporary left


def test_ply_reads_mesh_vertices(tmp_path):
    import trimesh

    box = trimesh.creation.box(extents=(1, 2, 3))
    box.export(tmp_path / "box.ply")
    np.testing.assert_allclose(np.sort(read_ply_points(tmp_path / "box.ply"), axis=0), np.sort(box.vertices, axis=0))


def test_bad_ply_is_an_error_naming_the_file(tmp_path):
    (tmp_path / "x.ply").write_text("hello\n")
    with pytest.raises(DataError, match=r"x\.ply: not a PLY file"):
        read_ply_points(tmp_path / "x.ply")
    with pytest.raises(DataError, match=r"y\.ply: PLY file not found"):
        read_ply_points(tmp_path / "y.ply")


def test_interpolate_poses_is_exact_for_constant_motion():
    from mapping.io.poses import interpolate_poses

    def pose(t):
        out = np.eye(4)
        out[:3, :3] = Rotation.from_rotvec([0.1 * t, 0.0, 0.3 * t]).as_matrix()
        out[:3, 3] = [10 * t, 2 * t, 0.5]
        return out

    knots = np.array([0.0, 0.1, 0.2])
    queries = np.array([-0.05, 0.03, 0.1, 0.17, 0.26])
    got = interpolate_poses(knots, np.stack([pose(t) for t in knots]), queries)
    np.testing.assert_allclose(got, np.stack([pose(t) for t in queries]), atol=1e-12)
