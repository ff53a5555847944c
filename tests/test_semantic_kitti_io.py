"""SemanticKITTI scans, labels, calibration, times and sequences: round trips and every bad-input error."""

import numpy as np
import pytest

from mapping.io.semantic_kitti import (
    DataError,
    SemanticKittiSequence,
    is_ignored,
    is_moving,
    read_calib,
    read_labels,
    read_scan,
    read_times,
    semantic_class,
    write_calib,
    write_labels,
    write_scan,
    write_sequence_poses,
    write_sequence_scan,
    write_times,
)
from mapping.simulation.drive import KITTI_TR


def random_poses(rng: np.random.Generator, count: int) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    poses = np.tile(np.eye(4), (count, 1, 1))
    poses[:, :3, :3] = Rotation.from_rotvec(rng.normal(0, 0.5, (count, 3))).as_matrix()
    poses[:, :3, 3] = rng.normal(0, 20, (count, 3))
    return poses


def test_scan_round_trip_keeps_float32_values(tmp_path):
    points = np.random.default_rng(0).normal(size=(1000, 4)).astype(np.float32)
    write_scan(tmp_path / "a.bin", points)
    assert (tmp_path / "a.bin").stat().st_size == 16 * 1000
    np.testing.assert_array_equal(read_scan(tmp_path / "a.bin"), points)


def test_xyz_scan_gets_zero_intensity(tmp_path):
    xyz = np.arange(12, dtype=np.float64).reshape(4, 3)
    write_scan(tmp_path / "a.bin", xyz)
    scan = read_scan(tmp_path / "a.bin")
    np.testing.assert_array_equal(scan[:, :3], xyz)
    np.testing.assert_array_equal(scan[:, 3], 0)


def test_truncated_scan_is_an_error_naming_the_file(tmp_path):
    path = tmp_path / "000000.bin"
    path.write_bytes(b"\0" * 20)
    with pytest.raises(DataError, match=r"000000\.bin.*not a multiple of 16"):
        read_scan(path)


def test_missing_scan_is_an_error(tmp_path):
    with pytest.raises(DataError, match="not found"):
        read_scan(tmp_path / "nope.bin")


def nonfinite_scan(tmp_path):
    points = np.ones((10, 4), dtype=np.float32)
    points[2, 0] = np.nan
    points[7, 2] = np.inf
    write_scan(tmp_path / "bad.bin", points)
    return tmp_path / "bad.bin"


def test_nonfinite_points_are_dropped_with_a_count(tmp_path):
    path = nonfinite_scan(tmp_path)
    with pytest.warns(UserWarning, match=r"bad\.bin: dropped 2 of 10"):
        scan = read_scan(path)
    assert scan.shape == (8, 4)
    assert np.isfinite(scan).all()


def test_nonfinite_points_are_an_error_when_asked(tmp_path):
    with pytest.raises(DataError, match=r"bad\.bin: 2 of 10 points have NaN or inf"):
        read_scan(nonfinite_scan(tmp_path), nonfinite="error")


def test_labels_round_trip_and_class_helpers(tmp_path):
    labels = np.array([0, 1, 9, 252 | (7 << 16), 259, 260, 10 | (3 << 16)], dtype=np.uint32)
    write_labels(tmp_path / "a.label", labels)
    back = read_labels(tmp_path / "a.label", num_points=len(labels))
    np.testing.assert_array_equal(back, labels)
    np.testing.assert_array_equal(semantic_class(back), [0, 1, 9, 252, 259, 260, 10])
    np.testing.assert_array_equal(is_moving(back), [False, False, False, True, True, False, False])
    np.testing.assert_array_equal(is_ignored(back), [True, True, False, False, False, False, False])


def test_label_count_mismatch_names_both_files_and_counts(tmp_path):
    write_labels(tmp_path / "000003.label", np.zeros(5, np.uint32))
    with pytest.raises(DataError, match=r"000003\.label: 5 labels but its scan .*000003\.bin has 6 points"):
        read_labels(tmp_path / "000003.label", 6, scan_path=tmp_path / "000003.bin")


def test_label_file_with_partial_entry_is_an_error(tmp_path):
    (tmp_path / "a.label").write_bytes(b"\0" * 7)
    with pytest.raises(DataError, match=r"a\.label.*not a multiple of 4"):
        read_labels(tmp_path / "a.label")


def test_calib_round_trip_and_kitti_text(tmp_path):
    write_calib(tmp_path / "calib.txt", {"P0": np.eye(4)[:3], "Tr": KITTI_TR})
    (tmp_path / "calib.txt").write_text((tmp_path / "calib.txt").read_text() + "calib_time: 09-Jan-2012 13:57:47\n")
    calib = read_calib(tmp_path / "calib.txt")
    assert set(calib) == {"P0", "Tr"}
    np.testing.assert_allclose(calib["Tr"], KITTI_TR, atol=1e-15)
    np.testing.assert_array_equal(calib["P0"], np.eye(4))


def test_calib_with_wrong_count_names_the_line(tmp_path):
    (tmp_path / "calib.txt").write_text("P0: 1 0 0 0 0 1 0 0 0 0 1 0\nTr: 1 2 3\n")
    with pytest.raises(DataError, match=r"calib\.txt:2: Tr has 3 numbers"):
        read_calib(tmp_path / "calib.txt")


def test_times_round_trip_and_bad_line(tmp_path):
    times = np.arange(5) * 0.1037
    write_times(tmp_path / "times.txt", times)
    np.testing.assert_allclose(read_times(tmp_path / "times.txt"), times, rtol=1e-6)
    (tmp_path / "times.txt").write_text("0.0\n0.1\nabc\n")
    with pytest.raises(DataError, match=r"times\.txt:3"):
        read_times(tmp_path / "times.txt")


def make_sequence(root, rng, count=3):
    folder = root / "sequences" / "00"
    scans = [rng.normal(size=(50 + k, 4)).astype(np.float32) for k in range(count)]
    labels = [rng.integers(0, 260, len(s)).astype(np.uint32) for s in scans]
    for k in range(count):
        write_sequence_scan(folder, k, scans[k], labels[k])
    lidar_poses = random_poses(rng, count)
    write_calib(folder / "calib.txt", {"Tr": KITTI_TR})
    write_sequence_poses(folder, lidar_poses, KITTI_TR)
    write_times(folder / "times.txt", np.arange(count) * 0.1)
    return folder, scans, labels, lidar_poses


def test_sequence_reads_scans_labels_times_and_lidar_poses(tmp_path):
    folder, scans, labels, lidar_poses = make_sequence(tmp_path, np.random.default_rng(1))
    sequence = SemanticKittiSequence(tmp_path, "00")
    assert len(sequence) == 3
    for k in range(3):
        np.testing.assert_array_equal(sequence.scan(k), scans[k])
        np.testing.assert_array_equal(sequence.labels(k), labels[k])
    np.testing.assert_allclose(sequence.timestamps, [0.0, 0.1, 0.2])
    np.testing.assert_allclose(sequence.poses, lidar_poses, atol=1e-6)
    camera_poses = np.loadtxt(folder / "poses.txt").reshape(-1, 3, 4)
    assert not np.allclose(camera_poses, lidar_poses[:, :3], atol=1e-3), "poses.txt must be in the camera frame"


def test_sequence_labels_follow_dropped_nonfinite_rows(tmp_path):
    folder, scans, labels, _ = make_sequence(tmp_path, np.random.default_rng(2), count=1)
    scans[0][4, 1] = np.nan
    write_scan(folder / "velodyne" / "000000.bin", scans[0])
    sequence = SemanticKittiSequence(tmp_path)
    with pytest.warns(UserWarning, match="dropped 1"):
        points = sequence.scan(0)
    assert len(points) == len(sequence.labels(0)) == len(labels[0]) - 1
    np.testing.assert_array_equal(sequence.labels(0), np.delete(labels[0], 4))


def test_sequence_point_times_follow_dropped_rows_and_are_checked(tmp_path):
    folder, scans, _, _ = make_sequence(tmp_path, np.random.default_rng(5), count=2)
    assert SemanticKittiSequence(tmp_path).point_times(0) is None
    (folder / "timestamps").mkdir()
    times = np.linspace(0.0, 0.1, len(scans[0]), dtype=np.float32)
    np.save(folder / "timestamps" / "000000.npy", times)
    np.save(folder / "timestamps" / "000001.npy", times[:5])
    scans[0][7, 2] = np.inf
    write_scan(folder / "velodyne" / "000000.bin", scans[0])
    sequence = SemanticKittiSequence(tmp_path)
    np.testing.assert_array_equal(sequence.point_times(0), np.delete(times, 7))
    with pytest.raises(DataError, match=r"000001\.npy: 5 timestamps but .*000001\.bin has"):
        sequence.point_times(1)


def test_sequence_label_count_mismatch_names_the_files(tmp_path):
    folder, *_ = make_sequence(tmp_path, np.random.default_rng(3), count=2)
    write_labels(folder / "labels" / "000001.label", np.zeros(3, np.uint32))
    with pytest.raises(DataError, match=r"000001\.label: 3 labels but its scan .*000001\.bin has 51 points"):
        SemanticKittiSequence(tmp_path).labels(1)


def test_sequence_without_poses_file_is_an_error(tmp_path):
    folder, *_ = make_sequence(tmp_path, np.random.default_rng(4), count=1)
    (folder / "poses.txt").unlink()
    with pytest.raises(DataError, match=r"poses\.txt: poses file not found"):
        _ = SemanticKittiSequence(tmp_path).poses


def test_missing_sequence_folder_is_an_error(tmp_path):
    with pytest.raises(DataError, match=r"sequences/07/velodyne"):
        SemanticKittiSequence(tmp_path, "7")


def test_failed_write_leaves_the_old_file(tmp_path):
    write_scan(tmp_path / "a.bin", np.ones((3, 4)))
    with pytest.raises(ValueError):
        write_scan(tmp_path / "a.bin", np.ones((3, 5)))
    assert read_scan(tmp_path / "a.bin").shape == (3, 4)
    assert [p.name for p in tmp_path.iterdir()] == ["a.bin"]


def test_a_sequence_folder_opens_directly_with_or_without_labels(tmp_path):
    folder, scans, labels, _ = make_sequence(tmp_path, np.random.default_rng(6), count=2)
    direct = SemanticKittiSequence(folder)
    assert direct.folder == folder and len(direct) == 2
    np.testing.assert_array_equal(direct.scan(1), scans[1])
    np.testing.assert_array_equal(direct.labels(1), labels[1])
    unlabelled = tmp_path / "drive"
    write_scan(unlabelled / "velodyne" / "000000.bin", scans[0])
    sequence = SemanticKittiSequence(unlabelled)
    np.testing.assert_array_equal(sequence[0], scans[0])
    with pytest.raises(DataError, match=r"drive/labels/000000\.label: label file not found"):
        sequence.labels(0)


def test_scan_index_out_of_range_names_the_count(tmp_path):
    make_sequence(tmp_path, np.random.default_rng(7), count=3)
    sequence = SemanticKittiSequence(tmp_path)
    np.testing.assert_array_equal(sequence.scan(-1), sequence.scan(2))
    for index in (3, -4):
        with pytest.raises(IndexError, match=rf"scan {index} out of range: .*velodyne holds 3 scans"):
            sequence.scan(index)
    with pytest.raises(IndexError, match="holds 3 scans"):
        sequence.labels(3)
    assert len(list(sequence)) == 3, "iteration stops at the end"


def test_empty_scan_warns_and_reads_as_no_points(tmp_path):
    path = tmp_path / "velodyne" / "000000.bin"
    path.parent.mkdir()
    path.write_bytes(b"")
    with pytest.warns(UserWarning, match=r"000000\.bin: empty scan \(0 points\)"):
        scan = SemanticKittiSequence(tmp_path).scan(0)
    assert scan.shape == (0, 4)
