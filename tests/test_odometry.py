"""Odometry on real KITTI scans: same poses as KISS-ICP's own loop, sensible motion, no NaN from timestamps."""

import numpy as np
import pytest
from kiss_icp.kiss_icp import KissICP
from scipy.spatial import cKDTree

from mapping.io.poses import read_kitti_poses, read_tum_poses
from mapping.io.semantic_kitti import read_scan
from mapping.odometry import Odometry, OdometryConfig

N_SCANS = 8


@pytest.fixture(scope="module")
def kitti_scans(shared_data):
    paths = sorted((shared_data / "kitti_city_22" / "velodyne").glob("*.bin"))[:N_SCANS]
    return [read_scan(p)[:, :3].astype(np.float64) for p in paths]


def test_poses_match_kiss_icp_and_motion_is_sensible(kitti_scans):
    config = OdometryConfig()
    odometry, kiss = Odometry(config), KissICP(config.to_kiss_config())
    for scan in kitti_scans:
        result = odometry.register(scan)
        frame, _ = kiss.register_frame(scan, np.array([]))
        np.testing.assert_allclose(result.pose, kiss.last_pose, atol=1e-6)
        np.testing.assert_allclose(result.points, frame)
        ranges = np.linalg.norm(scan[result.kept], axis=1)
        assert ranges.min() > 3.0 and ranges.max() < 100.0
        assert result.map_points.shape[0] < result.points.shape[0] and not result.deskewed
    poses = odometry.poses
    assert poses.shape == (N_SCANS, 4, 4)
    steps = np.linalg.norm(np.diff(poses[:, :3, 3], axis=0), axis=1)
    # a car in city traffic at 10 Hz: moving, well under 3 m a scan, mostly straight ahead, level
    assert 0.2 < np.median(steps) < 3.0
    assert abs(poses[-1, 0, 3]) > 3 * abs(poses[-1, 1, 3]) and abs(poses[-1, 2, 3]) < 1.0
    np.testing.assert_allclose(
        poses[:, :3, :3] @ poses[:, :3, :3].transpose(0, 2, 1), np.tile(np.eye(3), (N_SCANS, 1, 1)), atol=1e-9
    )


def test_poses_export_as_kitti_and_tum(kitti_scans, tmp_path):
    odometry = Odometry()
    for scan in kitti_scans[:3]:
        odometry.register(scan)
    odometry.write_kitti_poses(tmp_path / "poses_kitti.txt")
    odometry.write_tum_poses(tmp_path / "poses_tum.txt", timestamps=[0.0, 0.1, 0.2])
    np.testing.assert_allclose(read_kitti_poses(tmp_path / "poses_kitti.txt"), odometry.poses, atol=1e-8)
    times, poses = read_tum_poses(tmp_path / "poses_tum.txt")
    np.testing.assert_allclose(times, [0.0, 0.1, 0.2])
    np.testing.assert_allclose(poses, odometry.poses, atol=1e-7)


def test_map_points_are_registered_scan_points_at_half_voxel_spacing(kitti_scans):
    result = Odometry().register(kitti_scans[0])
    distance, _ = cKDTree(result.world_points()).query(result.map_points)
    assert result.map_points.shape[0] > 1000 and distance.max() < 1e-9
    voxels = np.floor(result.map_points / 0.25)
    assert np.unique(voxels, axis=0).shape[0] == voxels.shape[0]


def unusable_timestamps(kind: str, n: int) -> np.ndarray | None:
    return {"none": None, "empty": np.array([]), "constant": np.full(n, 0.05), "nan": np.full(n, np.nan)}[kind]


@pytest.mark.parametrize("kind", ["none", "empty", "constant", "nan"])
def test_unusable_timestamps_are_not_deskewed_and_give_no_nan(kitti_scans, kind):
    plain = Odometry(OdometryConfig(deskew=False))
    guarded = Odometry(OdometryConfig(deskew=True))
    for scan in kitti_scans[:3]:
        expected = plain.register(scan)
        result = guarded.register(scan, unusable_timestamps(kind, scan.shape[0]))
        assert not result.deskewed
        assert np.isfinite(result.points).all() and np.isfinite(result.pose).all()
        np.testing.assert_allclose(result.pose, expected.pose, atol=1e-9)


def test_deskewing_with_real_spread_moves_points(kitti_scans):
    odometry = Odometry(OdometryConfig(deskew=True))
    for scan in kitti_scans[:3]:
        azimuth = np.arctan2(scan[:, 1], scan[:, 0])
        result = odometry.register(scan, (np.pi - azimuth) / (2 * np.pi) * 0.1)
    assert result.deskewed and np.isfinite(result.points).all()
    assert np.abs(result.points - scan[result.kept]).max() > 0.05


def test_bad_input_is_rejected_clearly():
    odometry = Odometry()
    with pytest.raises(ValueError, match="shape"):
        odometry.register(np.zeros((10, 4)))
    with pytest.raises(ValueError, match="NaN"):
        odometry.register(np.full((10, 3), np.nan))
    with pytest.raises(ValueError, match="no point"):
        odometry.register(np.full((10, 3), 0.5))
    with pytest.raises(ValueError, match="timestamps"):
        Odometry(OdometryConfig(deskew=True)).register(np.full((10, 3), 5.0), np.zeros(3))
    with pytest.raises(ValueError, match="min_range"):
        OdometryConfig(min_range=50.0, max_range=10.0)
    with pytest.raises(ValueError, match="not a rotation"):
        Odometry().register(np.random.default_rng(0).normal(size=(500, 3)) * 10, pose=np.diag([1.0, 1.0, -1.0, 1.0]))


def test_a_given_pose_a_hair_off_orthogonal_is_taken_as_its_rotation():
    """Ground-truth poses from text are orthogonal to ~1e-12 only; KISS-ICP's Sophus aborted the process on them."""
    pose = np.eye(4)
    pose[:3, :3] += np.array([[0, -3e-14, 1.4e-12], [-3e-14, 0, -7e-13], [1.4e-12, -7e-13, 0]])
    pose[:3, 3] = [1.0, 2.0, 0.0]
    points = np.random.default_rng(1).normal(size=(2000, 3)) * 10
    result = Odometry().register(points, pose=pose)
    np.testing.assert_allclose(result.pose, pose, atol=1e-9)
    np.testing.assert_allclose(result.pose[:3, :3] @ result.pose[:3, :3].T, np.eye(3), atol=1e-15)


def simulate_drive(root, sensor: str, scans: int, seed: int = 3):
    """A simulated drive with ground-truth poses and per-point timestamps."""
    from mapping.io.semantic_kitti import SemanticKittiSequence
    from mapping.simulation.drive import simulate

    simulate(root, sensor, scans=scans, seed=seed)
    return SemanticKittiSequence(root)


@pytest.fixture(scope="module")
def simulated_drive(tmp_path_factory):
    return simulate_drive(tmp_path_factory.mktemp("sim_hdl64"), "hdl64", 20)


def relative_motion(poses: np.ndarray) -> np.ndarray:
    return np.linalg.inv(poses[:-1]) @ poses[1:]


@pytest.mark.parametrize("deskew", [False, True])
def test_wrapper_gives_the_poses_and_frames_of_a_plain_kiss_icp_loop(simulated_drive, deskew):
    """Runs on every clone: the layer that reaches into KissICP's internals must stay KISS-ICP 1.3's loop."""
    config = OdometryConfig(deskew=deskew)
    odometry, kiss = Odometry(config), KissICP(config.to_kiss_config())
    for index in range(len(simulated_drive)):
        scan = simulated_drive[index][:, :3].astype(np.float64)
        timestamps = simulated_drive.point_times(index).astype(np.float64)
        result = odometry.register(scan, timestamps)
        frame, _ = kiss.register_frame(scan, timestamps)
        np.testing.assert_allclose(result.pose, kiss.last_pose, atol=1e-9)
        np.testing.assert_allclose(result.points, frame, atol=1e-9)
        assert result.deskewed == deskew
    assert len(odometry.poses) == len(simulated_drive)


@pytest.mark.parametrize("deskew", [False, True])
def test_odometry_follows_the_simulated_ground_truth(simulated_drive, deskew):
    odometry = Odometry(OdometryConfig(deskew=deskew))
    for index in range(len(simulated_drive)):
        timestamps = np.load(simulated_drive.folder / "timestamps" / f"{index:06d}.npy")
        result = odometry.register(simulated_drive[index][:, :3].astype(np.float64), timestamps)
        assert np.isfinite(result.points).all()
    assert result.deskewed == deskew
    step_error = np.linalg.norm(
        relative_motion(odometry.poses)[:, :3, 3] - relative_motion(simulated_drive.poses)[:, :3, 3], axis=1
    )
    # KISS-ICP deskews from its third scan on (it needs a motion estimate), against a map built from
    # skewed scans: the steps settle after about ten scans, later the faster the ego (the skew of those
    # first scans grows with speed; at 0.9-1 m a step they are not settled by scan 8). Without deskewing
    # they match from the start.
    settled = step_error[10:] if deskew else step_error
    assert settled.max() < 0.05


def test_documented_livox_settings_track_a_simulated_livox_drive(tmp_path):
    drive = simulate_drive(tmp_path, "livox-avia", 12, seed=4)  # seed 3's street gives the 70-degree view little
    odometry = Odometry(OdometryConfig(voxel_size=0.25, max_range=50.0, min_range=1.0, deskew=False))
    for index in range(len(drive)):
        odometry.register(drive[index][:, :3].astype(np.float64))
    step_error = np.linalg.norm(
        relative_motion(odometry.poses)[:, :3, 3] - relative_motion(drive.poses)[:, :3, 3], axis=1
    )
    steps = np.linalg.norm(relative_motion(drive.poses)[:, :3, 3], axis=1)
    # the Livox frames are not deskewed: each is smeared by the ego's motion during it, so the error a step
    # grows with the step (about 6 % of it at 0.65 and 0.92 m steps); range noise, foliage speckle and mixed
    # pixels add to it (up to about 0.17 m on the worst step)
    assert np.median(step_error / steps) < 0.08 and step_error.max() < 0.2
