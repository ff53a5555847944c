"""Bags of a simulated drive written with rosbags' own writers (ROS 1 .bag, ROS 2 sqlite3 and mcap folders), as a
LiDAR driver would record them: PointCloud2 with or without a per-point time field, or Livox CustomMsg packets.

Scan i's header stamp is START_NS plus times.txt's time; the clouds hold the .bin files' points in file order.
"""

from pathlib import Path

import numpy as np

from mapping.io.rosbag import POINTCLOUD2, typestore
from mapping.io.semantic_kitti import SemanticKittiSequence

START_NS = 1_700_000_000 * 10**9
STORAGES = ("ros1", "sqlite3", "mcap")


def scan_stamps(sequence: SemanticKittiSequence) -> list[int]:
    """Each scan's header stamp, nanoseconds."""
    return [START_NS + int(round(t * 1e9)) for t in sequence.timestamps]


class BagWriter:
    """rosbags' Writer for `storage` (ros1, sqlite3, mcap) with its typestore and serializer, as a context manager."""

    def __init__(self, path: Path, storage: str):
        from rosbags.rosbag1 import Writer as Writer1
        from rosbags.rosbag2 import StoragePlugin
        from rosbags.rosbag2 import Writer as Writer2

        self.ros1 = storage == "ros1"
        self.store = typestore(ros1=self.ros1)
        if self.ros1:
            self.writer = Writer1(path)
        else:
            plugin = {"sqlite3": StoragePlugin.SQLITE3, "mcap": StoragePlugin.MCAP}[storage]
            self.writer = Writer2(path, version=9, storage_plugin=plugin)
        self.connections = {}

    def __enter__(self):
        self.writer.open()
        return self

    def __exit__(self, *exc):
        self.writer.close()

    def write(self, topic: str, msgtype: str, stamp_ns: int, msg) -> None:
        if topic not in self.connections:
            self.connections[topic] = self.writer.add_connection(topic, msgtype, typestore=self.store)
        serialize = self.store.serialize_ros1 if self.ros1 else self.store.serialize_cdr
        self.writer.write(self.connections[topic], stamp_ns, serialize(msg, msgtype))

    def header(self, stamp_ns: int, frame_id: str = "lidar", seq: int = 0):
        return make_header(self.store, self.ros1, stamp_ns, frame_id, seq)


def make_header(store, ros1: bool, stamp_ns: int, frame_id: str = "lidar", seq: int = 0):
    """A std_msgs/Header of `store`'s types (ROS 1's has a seq)."""
    stamp = store.types["builtin_interfaces/msg/Time"](sec=stamp_ns // 10**9, nanosec=stamp_ns % 10**9)
    return store.types["std_msgs/msg/Header"](stamp=stamp, frame_id=frame_id, **({"seq": seq} if ros1 else {}))


def pointcloud2(bag: BagWriter, points: np.ndarray, stamp_ns: int, times=None, time_field: str = "time", seq: int = 0):
    """A PointCloud2 of (N,4) x y z intensity float32 rows, with `time_field` after them where `times` (seconds)
    are given: `time` as float32 seconds (Velodyne), `t` as uint32 nanoseconds (Ouster)."""
    field = bag.store.types["sensor_msgs/msg/PointField"]
    names = [("x", np.float32, 7), ("y", np.float32, 7), ("z", np.float32, 7), ("intensity", np.float32, 7)]
    if times is not None:
        names.append((time_field, np.uint32, 6) if time_field == "t" else (time_field, np.float32, 7))
    dtype = np.dtype([(name, kind) for name, kind, _ in names])
    records = np.zeros(len(points), dtype)
    for column, name in enumerate("xyz"):
        records[name] = points[:, column]
    records["intensity"] = points[:, 3]
    if times is not None:
        records[time_field] = np.round(np.asarray(times, np.float64) * 1e9) if time_field == "t" else times
    fields = [
        field(name=name, offset=dtype.fields[name][1], datatype=code, count=1) for name, _, code in names
    ]  # fmt: skip
    return bag.store.types[POINTCLOUD2](
        header=bag.header(stamp_ns, seq=seq),
        height=1,
        width=len(points),
        fields=fields,
        is_bigendian=False,
        point_step=dtype.itemsize,
        row_step=dtype.itemsize * len(points),
        data=records.view(np.uint8).reshape(-1),
        is_dense=False,
    )


def write_pointcloud_bag(
    path: Path, folder: Path, storage: str, topics=("/points",), time_field: str | None = None
) -> Path:
    """The drive in `folder` as PointCloud2 messages on each of `topics` (with per-point `time_field`, or none)."""
    sequence = SemanticKittiSequence(folder, nonfinite="keep")
    with BagWriter(path, storage) as bag:
        for index, stamp in enumerate(scan_stamps(sequence)):
            times = sequence.point_times(index) if time_field else None
            msg = pointcloud2(bag, sequence.scan(index), stamp, times, time_field or "time", seq=index)
            for topic in topics:
                bag.write(topic, POINTCLOUD2, stamp, msg)
    return path


def write_livox_bag(
    path: Path,
    folder: Path,
    storage: str,
    packets: int = 1,
    package: str = "livox_ros_driver",
    topic: str = "/livox/lidar",
) -> Path:
    """The Livox drive in `folder` as CustomMsg messages as the driver sends them: each scan's points in time order
    (`livox_order`), cut into `packets` messages of consecutive points, each with the timebase of its first point
    and offset_time from it in nanoseconds."""
    sequence = SemanticKittiSequence(folder, nonfinite="keep")
    msgtype = f"{package}/msg/CustomMsg"
    with BagWriter(path, storage) as bag:
        point_type = bag.store.types[f"{package}/msg/CustomPoint"]
        seq = 0
        for index, stamp in enumerate(scan_stamps(sequence)):
            scan = sequence.scan(index)
            nanoseconds = np.round(sequence.point_times(index).astype(np.float64) * 1e9).astype(np.int64)
            for rows in np.array_split(livox_order(sequence, index), packets):
                timebase = stamp + int(nanoseconds[rows[0]])
                points = [
                    point_type(
                        offset_time=int(stamp + nanoseconds[row] - timebase),
                        x=float(scan[row, 0]),
                        y=float(scan[row, 1]),
                        z=float(scan[row, 2]),
                        reflectivity=int(np.clip(scan[row, 3] * 255, 0, 255)),
                        tag=0,
                        line=int(row % 6),
                    )
                    for row in rows
                ]
                msg = bag.store.types[msgtype](
                    header=bag.header(timebase, "livox_frame", seq),
                    timebase=timebase,
                    point_num=len(points),
                    lidar_id=0,
                    rsvd=np.zeros(3, np.uint8),
                    points=points,
                )
                bag.write(topic, msgtype, timebase, msg)
                seq += 1
    return path


def livox_order(sequence: SemanticKittiSequence, index: int) -> np.ndarray:
    """Scan `index`'s rows in the order a Livox driver sends them: by time (the simulator writes them by ray)."""
    return np.argsort(sequence.point_times(index), kind="stable")


def write_imu_bag(path: Path, storage: str, messages: int = 3) -> Path:
    """A bag without a point-cloud topic: sensor_msgs/Imu messages on /imu."""
    with BagWriter(path, storage) as bag:
        imu = bag.store.types["sensor_msgs/msg/Imu"]
        vector = bag.store.types["geometry_msgs/msg/Vector3"]
        quaternion = bag.store.types["geometry_msgs/msg/Quaternion"]
        for k in range(messages):
            stamp = START_NS + k * 10**7
            msg = imu(
                header=bag.header(stamp, "imu", k),
                orientation=quaternion(x=0.0, y=0.0, z=0.0, w=1.0),
                orientation_covariance=np.zeros(9),
                angular_velocity=vector(x=0.0, y=0.0, z=0.0),
                angular_velocity_covariance=np.zeros(9),
                linear_acceleration=vector(x=0.0, y=0.0, z=9.81),
                linear_acceleration_covariance=np.zeros(9),
            )
            bag.write("/imu", "sensor_msgs/msg/Imu", stamp, msg)
    return path


def truncate(path: Path, keep: float = 0.6) -> Path:
    """Cut the bag's storage file (the .bag file, a ROS 2 folder's .db3 or .mcap) to `keep` of its bytes."""
    files = [path] if path.is_file() else [p for p in path.iterdir() if p.suffix in (".db3", ".mcap")]
    for file in files:
        data = file.read_bytes()
        file.write_bytes(data[: int(len(data) * keep)])
    return path
