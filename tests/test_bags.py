"""`mosmap run` on ROS bags (mapping.io.rosbag): ROS 1 .bag, ROS 2 sqlite3 and mcap folders written with rosbags'
own writers from a short simulated drive (tests/bag_writers.py) give the labels the drive's SemanticKITTI folder
gives; Livox CustomMsg packets merge into the simulated scans; bad bags end in one line naming the file.

The network is the oracle (tests/oracle.py), put where `mosmap run` loads its predictor."""

import shutil

import numpy as np
import pytest
from typer.testing import CliRunner

from mapping.cli import app
from mapping.datasets import SemanticKittiDrive, open_drive
from mapping.io.rosbag import BagDrive, decode_custom_msg, decode_pointcloud2, typestore
from mapping.io.semantic_kitti import read_labels
from mapping.pipeline import PipelineConfig
from mapping.simulation import simulate
from tests.bag_writers import (
    START_NS,
    livox_order,
    make_header,
    truncate,
    write_imu_bag,
    write_livox_bag,
    write_pointcloud_bag,
)
from tests.oracle import LABEL_FOLDERS, assert_same_labels, mosmap_run

SCANS = 6


def one_line_error(args: list[str]):
    result = CliRunner().invoke(app, ["run", *map(str, args)])
    assert result.exit_code == 1, result.output
    assert result.stderr.count("\n") == 1, result.stderr
    return result.stderr


@pytest.fixture(scope="module")
def drive(tmp_path_factory):
    return simulate(tmp_path_factory.mktemp("sim") / "drive", "hdl64", SCANS, seed=21)


@pytest.fixture(scope="module")
def bags(drive, tmp_path_factory):
    """Each storage with and without per-point times: `time` float32 seconds (Velodyne) in the ROS 1 bag and
    sqlite3, `t` uint32 nanoseconds (Ouster) in mcap."""
    root = tmp_path_factory.mktemp("bags")
    written = {}
    for storage, time_field in (("ros1", "time"), ("sqlite3", "time"), ("mcap", "t")):
        for timed in (True, False):
            name = f"{storage}-{'timed' if timed else 'untimed'}" + (".bag" if storage == "ros1" else "")
            field = time_field if timed else None
            written[storage, timed] = write_pointcloud_bag(root / name, drive, storage, time_field=field)
    return written


@pytest.fixture(scope="module")
def reference(drive, tmp_path_factory):
    """`mosmap run` on the SemanticKITTI folder."""
    out = tmp_path_factory.mktemp("reference")
    mosmap_run(drive, out, drive)
    return out


@pytest.mark.parametrize("storage", ["ros1", "sqlite3", "mcap"])
@pytest.mark.parametrize("timed", [True, False], ids=["per-point time", "no time field"])
def test_a_bag_reads_the_drives_points_times_and_stamps(drive, bags, storage, timed):
    """Every point in file order, float32 values exactly; times relative to the scan's first, in seconds; read
    out of order (back to scan 1 restarts the stream, on to 5 skips)."""
    bag, semantic_kitti = open_drive(bags[storage, timed], dataloader="rosbag"), SemanticKittiDrive(drive)
    assert isinstance(bag, BagDrive) and len(bag) == SCANS and bag.topic == "/points" and bag.poses is None
    for index in (0, 2, 1, 5, 3):
        points, times = bag.read(index)
        expected, expected_times = semantic_kitti.read(index)
        np.testing.assert_array_equal(points, expected)
        if not timed:
            assert times is None
        elif storage == "mcap":  # nanoseconds as uint32
            np.testing.assert_allclose(times, expected_times - expected_times.min(), rtol=0, atol=1e-9)
        else:
            np.testing.assert_array_equal(times, expected_times - expected_times.min())
        assert bag.scan_time(index) == pytest.approx(START_NS * 1e-9 + semantic_kitti.scan_time(index), abs=1e-6)
        assert bag.scan_name(index) == f"{index:06d}" and bag.labels(index) is None


def test_an_mcap_file_alone_and_a_folder_of_split_ros1_bags(drive, bags, tmp_path):
    mcap = next(bags["mcap", True].glob("*.mcap"))
    assert len(open_drive(mcap, dataloader="mcap")) == SCANS
    split = tmp_path / "split"
    split.mkdir()
    shutil.copy(bags["ros1", True], split / "drive_0.bag")
    assert len(open_drive(split, dataloader="rosbag")) == SCANS


@pytest.mark.parametrize(
    "storage, timed, options",
    [
        ("ros1", True, []),  # a .bag file is recognised without --dataloader
        ("sqlite3", False, ["--dataloader", "rosbag"]),
        ("mcap", True, ["--dataloader", "mcap"]),
    ],
)
def test_mosmap_run_on_a_bag_gives_the_labels_of_the_semantic_kitti_folder(
    drive, bags, reference, tmp_path, storage, timed, options
):
    mosmap_run(bags[storage, timed], tmp_path, drive, *options)
    assert_same_labels(tmp_path, reference, SCANS)
    assert (tmp_path / "poses_kitti.txt").read_bytes() == (reference / "poses_kitti.txt").read_bytes()
    times = np.loadtxt(tmp_path / "poses_tum.txt")[:, 0]
    np.testing.assert_allclose(times - START_NS * 1e-9, np.loadtxt(reference / "poses_tum.txt")[:, 0], atol=1e-6)


def test_per_point_times_of_a_bag_deskew_as_the_drives_own(drive, bags, tmp_path):
    """With deskewing on, a bag's `time` field moves the points as the SemanticKITTI folder's timestamps do."""
    deskew = ["--set", "odometry.deskew=true", "-n", "4"]
    mosmap_run(drive, tmp_path / "folder", drive, *deskew)
    mosmap_run(bags["sqlite3", True], tmp_path / "bag", drive, *deskew)
    assert_same_labels(tmp_path / "bag", tmp_path / "folder", 4)
    assert (tmp_path / "bag" / "poses_kitti.txt").read_bytes() == (tmp_path / "folder" / "poses_kitti.txt").read_bytes()


@pytest.fixture(scope="module")
def livox(tmp_path_factory):
    return simulate(tmp_path_factory.mktemp("sim") / "livox", "livox-avia", SCANS, seed=32)


@pytest.mark.parametrize(
    "storage, packets, package",
    [("ros1", 4, "livox_ros_driver"), ("sqlite3", 1, "livox_ros_driver2"), ("mcap", 3, "livox_ros_driver2")],
)
def test_livox_custommsg_packets_of_a_scan_period_merge_into_one_scan(livox, tmp_path, storage, packets, package):
    """The driver's packets (4 or 3 a 100 ms frame, or one) come back as the simulated scans: every point, in the
    order the driver sends them (by time), with its offset_time as the per-point time."""
    path = tmp_path / ("livox.bag" if storage == "ros1" else "livox")
    drive = open_drive(write_livox_bag(path, livox, storage, packets, package), dataloader="rosbag")
    semantic_kitti = SemanticKittiDrive(livox)
    assert len(drive) == SCANS and drive.livox and drive.msgtype == f"{package}/msg/CustomMsg"
    for index in range(SCANS):
        points, times = drive.read(index)
        expected, expected_times = semantic_kitti.read(index)
        expected_times = expected_times.astype(np.float64)
        order = livox_order(semantic_kitti.sequence, index)
        np.testing.assert_array_equal(points, expected[order])
        np.testing.assert_allclose(times, expected_times[order] - expected_times.min(), rtol=0, atol=2e-9)
        first = START_NS * 1e-9 + semantic_kitti.scan_time(index) + expected_times.min()
        assert drive.scan_time(index) == pytest.approx(first, abs=1e-6)


def test_a_scan_period_of_two_frames_merges_two_frames(livox, tmp_path):
    bag = write_livox_bag(tmp_path / "livox.bag", livox, "ros1", packets=2)
    assert len(BagDrive(bag, scan_period=0.2)) == SCANS // 2
    assert [len(BagDrive(bag, scan_period=0.2).read(i)[0]) for i in range(2)] == [
        len(SemanticKittiDrive(livox).read(2 * i)[0]) + len(SemanticKittiDrive(livox).read(2 * i + 1)[0])
        for i in range(2)
    ]


def test_mosmap_run_on_a_livox_custommsg_bag(livox, tmp_path):
    """The same scan count and points a scan as the SemanticKITTI folder of the drive."""
    bag = write_livox_bag(tmp_path / "livox", livox, "mcap", packets=4, package="livox_ros_driver2")
    mosmap_run(bag, tmp_path / "out", livox, "--dataloader", "mcap", "--config", "livox")
    for folder in LABEL_FOLDERS:
        labels = sorted((tmp_path / "out" / "labels" / folder).glob("*.label"))
        assert [p.stem for p in labels] == [f"{i:06d}" for i in range(SCANS)]
        for index, path in enumerate(labels):
            assert len(read_labels(path)) == len(read_labels(livox / "labels" / path.name)), index


def test_a_ros2_bag_without_message_definitions_reads_with_the_shipped_types(drive, livox, tmp_path):
    """ROS 2 Humble's recorder stores no definitions: the drive decodes with ROS 2's and the Livox types."""
    import sqlite3

    bags = {
        "points": write_pointcloud_bag(tmp_path / "points", drive, "sqlite3"),
        "livox": write_livox_bag(tmp_path / "livox", livox, "sqlite3", packets=2, package="livox_ros_driver2"),
    }
    for name, bag in bags.items():
        database = sqlite3.connect(next(bag.glob("*.db3")))
        with database:
            database.execute("DELETE FROM message_definitions")
        database.close()
        reader = BagDrive(bag)
        expected = SemanticKittiDrive(drive if name == "points" else livox).read(1)[0]
        assert len(reader) == SCANS and len(reader.read(1)[0]) == len(expected)


@pytest.mark.parametrize("bigendian", [False, True])
def test_an_organized_cloud_with_padded_rows(bigendian):
    """Two rows of three points, 4 bytes of padding after each row, float64 x y z, uint32 `t`; either byte order."""
    store = typestore()
    field = store.types["sensor_msgs/msg/PointField"]
    order = ">" if bigendian else "<"
    dtype = np.dtype([("x", order + "f8"), ("y", order + "f8"), ("z", order + "f8"), ("t", order + "u4")])
    records = np.zeros((2, 3), dtype)
    for name, values in zip("xyz", np.arange(18.0).reshape(3, 2, 3), strict=True):
        records[name] = values
    records["t"] = [[5, 6, 7], [8, 9, 10]]
    rows = np.concatenate([records.view(np.uint8).reshape(2, -1), np.full((2, 4), 255, np.uint8)], axis=1)
    fields = [field(name=n, offset=dtype.fields[n][1], datatype=8 if n != "t" else 6, count=1) for n in dtype.names]
    msg = store.types["sensor_msgs/msg/PointCloud2"](
        header=make_header(store, False, START_NS),
        height=2,
        width=3,
        fields=fields,
        is_bigendian=bigendian,
        point_step=dtype.itemsize,
        row_step=rows.shape[1],
        data=rows.reshape(-1),
        is_dense=True,
    )
    points, times = decode_pointcloud2(msg)
    np.testing.assert_array_equal(points, np.arange(18.0).reshape(3, 6).T)
    np.testing.assert_allclose(times, np.arange(6) * 1e-9)


@pytest.mark.parametrize("frame_id", ["", "l", "livox_frame", "abcdefg"])
@pytest.mark.parametrize("storage", ["ros1", "mcap"])
def test_custommsg_bytes_decode_as_rosbags_deserializes_them(frame_id, storage):
    """The straight decoding of CustomMsg bytes (ROS 1, CDR with its alignment after frame_id) matches rosbags'."""
    ros1 = storage == "ros1"
    store = typestore(ros1=ros1)
    point = store.types["livox_ros_driver/msg/CustomPoint"]
    rng = np.random.default_rng(len(frame_id))
    points = [
        point(offset_time=int(i * 1000), x=float(x), y=float(y), z=float(z), reflectivity=i % 256, tag=16, line=i % 6)
        for i, (x, y, z) in enumerate(rng.normal(size=(7, 3)).astype(np.float32))
    ]
    msg = store.types["livox_ros_driver/msg/CustomMsg"](
        header=make_header(store, ros1, START_NS + 12345, frame_id, 3),
        timebase=START_NS + 999,
        point_num=len(points),
        lidar_id=1,
        rsvd=np.zeros(3, np.uint8),
        points=points,
    )
    msgtype = "livox_ros_driver/msg/CustomMsg"
    raw = store.serialize_ros1(msg, msgtype) if ros1 else store.serialize_cdr(msg, msgtype)
    stamp, timebase, decoded = decode_custom_msg(raw, ros2=not ros1)
    assert (stamp, timebase) == (START_NS + 12345, START_NS + 999)
    for name in ("offset_time", "x", "y", "z", "reflectivity", "tag", "line"):
        np.testing.assert_array_equal(decoded[name], [getattr(p, name) for p in points])


def test_topic_picks_one_of_several_point_cloud_topics(drive, tmp_path):
    bag = write_pointcloud_bag(tmp_path / "two.bag", drive, "ros1", topics=("/front/points", "/rear/points"))
    error = one_line_error([bag, "--out", tmp_path / "out"])
    assert error == (f"error: {bag}: several point-cloud topics (/front/points, /rear/points); pick one with --topic\n")
    mosmap_run(bag, tmp_path / "out", drive, "--topic", "/rear/points", "-n", "2")
    assert PipelineConfig.from_yaml(tmp_path / "out" / "config.yaml").data.topic == "/rear/points"
    assert len(list((tmp_path / "out" / "labels" / "belief").glob("*.label"))) == 2
    missing = one_line_error([bag, "--out", tmp_path / "o2", "--topic", "/points"])
    assert missing.startswith(f"error: {bag}: no topic /points; its point-cloud topics: /front/points, /rear/points")


@pytest.mark.parametrize("storage", ["ros1", "sqlite3", "mcap"])
def test_a_bag_without_a_point_cloud_topic_fails_in_one_line(tmp_path, storage):
    bag = write_imu_bag(tmp_path / ("imu.bag" if storage == "ros1" else "imu"), storage)
    error = one_line_error([bag, "--out", tmp_path / "out", "--dataloader", "rosbag"])
    assert error.startswith(f"error: {bag}: no sensor_msgs/PointCloud2 or Livox CustomMsg topic (/imu (sensor_msgs")
    assert "record the LiDAR driver's point-cloud topic" in error
    topic = one_line_error([bag, "--out", tmp_path / "out", "--dataloader", "rosbag", "--topic", "/imu"])
    assert topic.startswith(f"error: {bag}: topic /imu carries sensor_msgs/msg/Imu, not PointCloud2")


@pytest.mark.parametrize("storage", ["ros1", "sqlite3", "mcap"])
def test_a_truncated_bag_fails_in_one_line_naming_it(drive, tmp_path, storage):
    bag = write_pointcloud_bag(tmp_path / ("cut.bag" if storage == "ros1" else "cut"), drive, storage)
    truncate(bag, 0.6)
    error = one_line_error([bag, "--out", tmp_path / "out", "--dataloader", "rosbag"])
    assert error.startswith(f"error: {bag}: cannot read the bag (") and "reindex" in error
    assert not (tmp_path / "out").exists()


def test_a_file_that_is_no_bag_and_topic_without_a_bag(drive, tmp_path):
    text = tmp_path / "notes.txt"
    text.write_text("no bag")
    assert one_line_error([text, "--out", tmp_path / "out", "--dataloader", "rosbag"]).startswith(
        f"error: {text}: not a bag (.bag, .mcap or .db3 file, or a ROS 2 bag folder)"
    )
    assert one_line_error([drive, "--out", tmp_path / "out", "--topic", "/points"]).startswith(
        f"error: {drive}: --topic /points is for bags"
    )
