"""The DynamicMap benchmark's format (mapping.io.dynamicmap): a simulated drive written as DIR/pcd/NNNNNN.pcd (world
frame points, binary float32 x y z intensity, VIEWPOINT the sensor pose, as the benchmark's own extraction scripts
write them) runs with its VIEWPOINT poses and gives the SemanticKITTI folder's `--gt-poses` labels.

PCD files written by Open3D (an independent writer) read back; the benchmark output header reads in Open3D."""

import numpy as np
import pytest
from typer.testing import CliRunner

from mapping.cli import app
from mapping.datasets import open_drive
from mapping.io.dynamicmap import (
    DynamicMapDrive,
    pcd_header,
    pose_viewpoint,
    read_pcd,
    read_pcd_header,
    viewpoint_pose,
    write_pcd,
)
from mapping.io.poses import read_kitti_poses
from mapping.io.semantic_kitti import SemanticKittiSequence
from mapping.odometry import transform
from mapping.pipeline import PipelineConfig
from mapping.simulation import simulate
from mosmap_common import DataError
from tests.oracle import assert_same_labels, mosmap_run

SCANS = 6


def write_dynamicmap_folder(drive, folder, **pcd):
    """The drive's scans as DynamicMap frames: world points (the drive's LiDAR poses) and VIEWPOINT poses."""
    sequence = SemanticKittiSequence(drive, nonfinite="keep")
    for index, pose in enumerate(sequence.poses):
        scan = sequence.scan(index)
        world = transform(scan[:, :3].astype(np.float64), pose)
        write_pcd(folder / "pcd" / f"{index:06d}.pcd", world, pose_viewpoint(pose), intensity=scan[:, 3], **pcd)
    return folder


@pytest.fixture(scope="module")
def drive(tmp_path_factory):
    return simulate(tmp_path_factory.mktemp("sim") / "drive", "hdl64", SCANS, seed=21)


@pytest.fixture(scope="module")
def dynamicmap(drive, tmp_path_factory):
    return write_dynamicmap_folder(drive, tmp_path_factory.mktemp("dynamicmap") / "00")


def test_mosmap_run_on_a_dynamicmap_folder_takes_its_viewpoints(drive, dynamicmap, tmp_path):
    assert open_drive(dynamicmap).prefers_given_poses and not hasattr(open_drive(drive), "prefers_given_poses")
    mosmap_run(drive, tmp_path / "folder", drive, "--gt-poses")
    mosmap_run(dynamicmap, tmp_path / "dynamicmap", drive)
    assert PipelineConfig.from_yaml(tmp_path / "dynamicmap" / "config.yaml").data.gt_poses is None  # its own
    assert_same_labels(tmp_path / "dynamicmap", tmp_path / "folder", SCANS)
    np.testing.assert_allclose(
        read_kitti_poses(tmp_path / "dynamicmap" / "poses_kitti.txt"),
        read_kitti_poses(tmp_path / "folder" / "poses_kitti.txt"),
        atol=1e-9,
    )


def test_odometry_registers_a_dynamicmap_folder_with_kiss_icp(drive, dynamicmap, tmp_path):
    mosmap_run(dynamicmap, tmp_path / "out", drive, "--odometry", "-n", "3")
    assert not PipelineConfig.from_yaml(tmp_path / "out" / "config.yaml").data.gt_poses
    sequence = SemanticKittiSequence(drive)
    truth = np.linalg.inv(sequence.poses[0]) @ sequence.poses[:3]
    estimated = read_kitti_poses(tmp_path / "out" / "poses_kitti.txt")
    assert np.abs(estimated[:, :3, 3] - truth[:, :3, 3]).max() < 0.3  # KISS-ICP's, close to the VIEWPOINTs
    both = CliRunner().invoke(app, ["run", str(dynamicmap), "--out", str(tmp_path / "o"), "--odometry", "--gt-poses"])
    assert both.exit_code == 2 and both.stderr.startswith("error: --gt-poses takes the drive's poses")


def test_the_drive_moves_world_points_into_each_sensor_frame(drive, dynamicmap):
    sequence = SemanticKittiSequence(drive, nonfinite="keep")
    frames = open_drive(dynamicmap)
    assert isinstance(frames, DynamicMapDrive) and len(frames) == SCANS and not frames.has_labels
    np.testing.assert_allclose(frames.poses, sequence.poses, atol=1e-12)
    for index in (0, 5):
        points, times = frames.read(index)
        assert times is None and frames.scan_name(index) == f"{index:06d}"
        np.testing.assert_allclose(points, sequence.scan(index)[:, :3], atol=5e-5)  # float32 world coordinates


@pytest.mark.parametrize("data", ["binary", "ascii"])
def test_pcd_files_written_by_open3d_read_back(tmp_path, data):
    """Open3D writes the benchmark's header (x y z float32); with a VIEWPOINT put in, the drive reads its points."""
    import open3d as o3d

    rng = np.random.default_rng(3)
    world = rng.uniform(-30, 30, size=(500, 3))
    pose = viewpoint_pose((1.5, -2.0, 0.3, 0.9, 0.1, -0.2, 0.3))
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(world))
    path = tmp_path / "00" / "pcd" / "000000.pcd"
    path.parent.mkdir(parents=True)
    o3d.io.write_point_cloud(str(path), cloud, write_ascii=data == "ascii")
    viewpoint = " ".join(map(str, pose_viewpoint(pose)))
    path.write_bytes(path.read_bytes().replace(b"VIEWPOINT 0 0 0 1 0 0 0", f"VIEWPOINT {viewpoint}".encode()))
    assert read_pcd_header(path).data == data
    np.testing.assert_allclose(read_pcd(path), world, rtol=1e-6, atol=1e-5)
    frames = DynamicMapDrive(tmp_path / "00")
    np.testing.assert_allclose(frames.poses[0], pose, atol=1e-12)
    np.testing.assert_allclose(frames.read(0)[0], transform(world, np.linalg.inv(pose)), atol=1e-4)


def test_ascii_and_float64_pcds_of_ours_read_back_exactly(tmp_path):
    points = np.random.default_rng(4).normal(size=(50, 3)) * 20
    for data, dtype in (("ascii", "f8"), ("binary", "f8"), ("ascii", "f4")):
        path = tmp_path / f"{data}-{dtype}.pcd"
        write_pcd(path, points, intensity=np.arange(50), data=data, dtype=dtype)
        expected = points if dtype == "f8" else points.astype(np.float32).astype(np.float64)
        np.testing.assert_array_equal(read_pcd(path), expected)


def test_viewpoints_and_poses_convert_both_ways():
    rng = np.random.default_rng(5)
    for _ in range(50):
        q = rng.normal(size=4)
        pose = viewpoint_pose((*rng.normal(size=3), *q))
        again = viewpoint_pose(pose_viewpoint(pose))
        np.testing.assert_allclose(again, pose, atol=1e-12)
        np.testing.assert_allclose(pose[:3, :3] @ pose[:3, :3].T, np.eye(3), atol=1e-12)
    np.testing.assert_array_equal(viewpoint_pose((0, 0, 0, 1, 0, 0, 0)), np.eye(4))


def test_mosmap_output_pcd_holds_exactly_the_points_labels_map_calls_static(drive, dynamicmap, tmp_path):
    """In the benchmark's layout (`pcd_header(n)`, n x 3 float32, what Open3D and PCL read) and the sequence's world
    frame: every finite input point labels/map calls static, of every scan, and no other."""
    import open3d as o3d

    from mapping.io.semantic_kitti import MOVING_LABEL, read_labels

    mosmap_run(dynamicmap, tmp_path / "out", drive)
    path = tmp_path / "out" / "mosmap_output.pcd"
    data = path.read_bytes()
    written = np.frombuffer(data[data.index(b"DATA binary\n") + 12 :], "<f4").reshape(-1, 3)
    header = pcd_header(len(written))
    assert data.startswith(header) and b"FIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\n" in header
    np.testing.assert_array_equal(np.asarray(o3d.io.read_point_cloud(str(path)).points, np.float32), written)
    expected = []
    frames = DynamicMapDrive(dynamicmap)
    for index in range(SCANS):
        world = read_pcd(dynamicmap / "pcd" / f"{index:06d}.pcd")
        static = read_labels(tmp_path / "out" / "labels" / "map" / f"{index:06d}.label") != MOVING_LABEL
        expected.append(world[static & np.isfinite(world).all(axis=1)])
    expected = np.concatenate(expected).astype(np.float32)
    assert len(frames) == SCANS and len(written) == len(expected) > 10_000
    order = [np.lexsort(points.T[::-1]) for points in (written, expected)]
    np.testing.assert_allclose(written[order[0]], expected[order[1]], atol=2e-3)  # float32 through two frames


def test_a_pcd_without_viewpoint_fails_in_one_line_naming_it(drive, tmp_path):
    folder = tmp_path / "00"
    write_pcd(folder / "pcd" / "000000.pcd", np.ones((10, 3)), (0, 0, 0, 1, 0, 0, 0))
    write_pcd(folder / "pcd" / "000001.pcd", np.ones((10, 3)), viewpoint=None)
    result = CliRunner().invoke(app, ["run", str(folder), "--out", str(tmp_path / "out")])
    assert result.exit_code == 1 and result.stderr.count("\n") == 1
    assert result.stderr.startswith(f"error: {folder / 'pcd' / '000001.pcd'}: no VIEWPOINT line")
    assert "--dataloader generic" in result.stderr and not (tmp_path / "out").exists()


def test_a_truncated_pcd_is_a_data_error_naming_it(tmp_path):
    path = tmp_path / "00" / "pcd" / "000000.pcd"
    write_pcd(path, np.ones((100, 3)), (0, 0, 0, 1, 0, 0, 0))
    path.write_bytes(path.read_bytes()[:-7])
    drive = DynamicMapDrive(tmp_path / "00")
    with pytest.raises(DataError, match=f"{path}: 1193 data bytes, .* the file is truncated"):
        drive.read(0)
