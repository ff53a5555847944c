"""LiDAR drives recorded in ROS bags: one point-cloud topic of a ROS 1 `.bag`, a ROS 2 bag folder (sqlite3 or
mcap storage), a lone `.mcap` or `.db3` file, or a folder of split ROS 1 `.bag` files. Read with `rosbags`.

`BagDrive(path, topic=None, scan_period=0.1)` is a drive as `mapping.datasets` describes it. Two message types:

* sensor_msgs/PointCloud2: one message a scan. x y z (float32 or float64, every row kept in message order, NaN
  rows included: the pipeline masks them) and, where the cloud has one of TIME_FIELDS, per-point times for
  deskewing: relative to the scan's earliest point, in seconds for integer fields (taken as nanoseconds, as
  Ouster's `t` and Livox's `offset_time`), in the field's own unit for float fields (seconds for Velodyne's
  `time`, Hesai's and Robosense's `timestamp`; nanoseconds for livox_ros_driver2's float64 `timestamp`). KISS-ICP
  normalises times by their spread, so the unit does not matter.
* livox_ros_driver/CustomMsg and livox_ros_driver2/CustomMsg (LIVOX_CUSTOM_MSGS): the definitions are
  registered with rosbags (for bags that carry none), the points decoded straight from the message bytes.
  The driver publishes one message a frame (100 ms by default) or smaller packets: consecutive messages whose
  `timebase` falls in the same `scan_period` (counted from the first message's, within 1 % of a period) are
  one scan. Per-point times: `timebase + offset_time` in seconds from the scan's earliest point.

The topic: `topic`, else the bag's only point-cloud topic; DataError listing them otherwise. Scans are read
in order from one message stream; asking for an earlier scan than the last starts the stream again, a later
one skips the messages between without decoding them. `scan_time(i)` is the scan's header stamp (seconds).
A bag rosbags cannot open (truncated, not indexed, damaged) is a DataError naming the file.
"""

from __future__ import annotations

import os
import struct
from contextlib import suppress
from pathlib import Path

import numpy as np

from mosmap_common import DataError

POINTCLOUD2 = "sensor_msgs/msg/PointCloud2"
LIVOX_PACKAGES = ("livox_ros_driver", "livox_ros_driver2")
LIVOX_CUSTOM_MSGS = tuple(f"{package}/msg/CustomMsg" for package in LIVOX_PACKAGES)
POINT_CLOUD_TYPES = (POINTCLOUD2, *LIVOX_CUSTOM_MSGS)
# Per-point time fields of PointCloud2 drivers, the first present is taken: Velodyne `time`, Ouster `t`, Hesai,
# Robosense and livox_ros_driver2 `timestamp`, Livox-converted clouds `offset_time`, others.
TIME_FIELDS = ("time", "t", "timestamp", "timestamps", "time_stamp", "offset_time", "time_offset", "time_offset_ns")
BAG_SUFFIXES = (".bag", ".mcap", ".db3")

# livox_ros_driver's msg/CustomPoint.msg and msg/CustomMsg.msg; livox_ros_driver2 has the same two.
CUSTOM_POINT_MSG = """\
uint32 offset_time
float32 x
float32 y
float32 z
uint8 reflectivity
uint8 tag
uint8 line
"""
CUSTOM_MSG_MSG = """\
std_msgs/Header header
uint64 timebase
uint32 point_num
uint8 lidar_id
uint8[3] rsvd
CustomPoint[] points
"""

# PointField datatypes (sensor_msgs/PointField constants) as numpy kinds.
POINTFIELD_TYPES = {1: "i1", 2: "u1", 3: "i2", 4: "u2", 5: "i4", 6: "u4", 7: "f4", 8: "f8"}
CUSTOM_POINT_FIELDS = {
    "names": ["offset_time", "x", "y", "z", "reflectivity", "tag", "line"],
    "formats": ["u4", "f4", "f4", "f4", "u1", "u1", "u1"],
    "offsets": [0, 4, 8, 12, 16, 17, 18],
}


def livox_types() -> dict:
    """rosbags type definitions of both Livox drivers' CustomMsg and CustomPoint (`Typestore.register` takes it)."""
    from rosbags.typesys import get_types_from_msg

    types = {}
    for package in LIVOX_PACKAGES:
        types.update(get_types_from_msg(CUSTOM_POINT_MSG, f"{package}/msg/CustomPoint"))
        types.update(get_types_from_msg(CUSTOM_MSG_MSG, f"{package}/msg/CustomMsg"))
    return types


def typestore(ros1: bool = False):
    """A rosbags typestore of ROS 2 Humble's (`ros1`: Noetic's) messages and the Livox CustomMsg types."""
    from rosbags.typesys import Stores, get_typestore

    store = get_typestore(Stores.ROS1_NOETIC if ros1 else Stores.ROS2_HUMBLE)
    store.register(livox_types())
    return store


def is_bag(path: str | os.PathLike) -> bool:
    """Whether `path` looks like a bag: a .bag/.mcap/.db3 file, a ROS 2 bag folder (metadata.yaml) or a folder
    holding .bag files."""
    path = Path(path)
    if path.is_file():
        return path.suffix in BAG_SUFFIXES
    return path.is_dir() and ((path / "metadata.yaml").is_file() or any(path.glob("*.bag")))


def bag_paths(path: Path) -> list[Path]:
    """What rosbags' AnyReader opens for `path`: the file or ROS 2 folder itself, or a folder's split .bag files."""
    if path.is_dir() and not (path / "metadata.yaml").is_file():
        split = sorted(path.glob("*.bag"))
        if split:
            return split
        raise DataError(f"{path}: neither a ROS 2 bag folder (no metadata.yaml) nor a folder of ROS 1 .bag files")
    if path.is_file() and path.suffix not in BAG_SUFFIXES:
        raise DataError(f"{path}: not a bag (.bag, .mcap or .db3 file, or a ROS 2 bag folder)")
    return [path]


def _one_line(error: BaseException) -> str:
    return " ".join(str(error).split()) or type(error).__name__


def _time_field(fields) -> object | None:
    """The PointField of the cloud's per-point time (TIME_FIELDS order), None without one."""
    by_name = {field.name: field for field in fields}
    return next((by_name[name] for name in TIME_FIELDS if name in by_name), None)


def decode_pointcloud2(msg) -> tuple[np.ndarray, np.ndarray | None]:
    """(N,3) float64 x y z of every point of a PointCloud2 message (row order, NaN rows kept) and (N,) float64
    per-point times relative to the earliest (module docstring), or None without a time field. ValueError
    when the cloud has no float x y z or holds fewer bytes than its fields and sizes say."""
    fields = {field.name: field for field in msg.fields}
    missing = [name for name in "xyz" if name not in fields]
    if missing:
        raise ValueError(f"PointCloud2 without field {', '.join(missing)} (fields: {', '.join(fields) or 'none'})")
    order = ">" if msg.is_bigendian else "<"
    wanted = {name: fields[name] for name in "xyz"}
    time_field = _time_field(msg.fields)
    if time_field is not None:
        wanted["time"] = time_field
    for name, field in wanted.items():
        if field.datatype not in POINTFIELD_TYPES:
            raise ValueError(f"PointCloud2 field {field.name} has unknown datatype {field.datatype}")
        if name in "xyz" and POINTFIELD_TYPES[field.datatype][0] != "f":
            raise ValueError(f"PointCloud2 field {name} is not float32 or float64 (datatype {field.datatype})")
    n, step, width = int(msg.width) * int(msg.height), int(msg.point_step), int(msg.width)
    dtype = np.dtype(
        {
            "names": list(wanted),
            "formats": [order + POINTFIELD_TYPES[field.datatype] for field in wanted.values()],
            "offsets": [int(field.offset) for field in wanted.values()],
            "itemsize": step,
        }
    )
    data, height = np.frombuffer(msg.data, np.uint8), int(msg.height)
    padded = height > 1 and int(msg.row_step) > width * step  # rows with padding after their points
    need = (height - 1) * int(msg.row_step) + width * step if padded else n * step
    if len(data) < need:
        raise ValueError(f"PointCloud2 of {n} points of {step} bytes holds {len(data)} data bytes, not {need}")
    if n == 0:
        return np.zeros((0, 3)), None if time_field is None else np.zeros(0)
    if padded:
        rows = np.zeros(height * int(msg.row_step), np.uint8)
        rows[:need] = data[:need]
        data = rows.reshape(height, int(msg.row_step))[:, : width * step].reshape(-1)
    records = np.frombuffer(np.ascontiguousarray(data[: n * step]), dtype, count=n)
    points = np.column_stack([records["x"], records["y"], records["z"]]).astype(np.float64)
    if time_field is None:
        return points, None
    return points, relative_times(records["time"])


def relative_times(values: np.ndarray) -> np.ndarray:
    """(N,) float64 times from a time field's values: minus the earliest; integers (nanoseconds) in seconds."""
    if values.dtype.kind in "iu":
        values = values.astype(np.int64)
        return ((values - values.min()) * 1e-9) if len(values) else np.zeros(0)
    values = values.astype(np.float64)
    finite = values[np.isfinite(values)]
    return values - finite.min() if len(finite) else values


def _custom_msg_prefix(raw, ros2: bool) -> tuple[int, int, int, str]:
    """(header stamp ns, timebase ns, offset of the points' array length, byte order) of a serialized CustomMsg."""
    raw = memoryview(raw)
    if not ros2:
        sec, nsec, length = struct.unpack_from("<III", raw, 4)
        at = 16 + length
        (timebase,) = struct.unpack_from("<Q", raw, at)
        return sec * 1_000_000_000 + nsec, timebase, at + 16, "<"
    if len(raw) < 4 or raw[0] != 0 or raw[1] not in (0, 1):
        raise ValueError("not a CDR message")
    order = "<" if raw[1] else ">"
    sec, nsec, length = struct.unpack_from(order + "iII", raw, 4)
    at = 12 + length
    at += -at % 8  # timebase is 8-aligned (CDR offsets count from after the 4-byte encapsulation)
    (timebase,) = struct.unpack_from(order + "Q", raw, 4 + at)
    return sec * 1_000_000_000 + nsec, timebase, 4 + at + 16, order


def decode_custom_msg(raw, ros2: bool) -> tuple[int, int, np.ndarray]:
    """(header stamp ns, timebase ns, structured points offset_time x y z reflectivity tag line) of a serialized
    Livox CustomMsg (ROS 1 or CDR bytes). ValueError when the bytes do not hold that layout."""
    stamp, timebase, at, order = _custom_msg_prefix(raw, ros2)
    raw = memoryview(raw)
    (count,) = struct.unpack_from(order + "I", raw, at)
    stride = 20 if ros2 else 19  # CDR pads each 19-byte point to its 4-byte alignment
    start, need = at + 4, count * stride - (1 if ros2 and count else 0)
    end = len(raw) if ros2 else start + need
    if len(raw) - start < need or (not ros2 and end != len(raw)) or (ros2 and len(raw) - start - need > 3):
        raise ValueError(f"CustomMsg of {count} points has {len(raw) - start} point bytes, not {need}")
    body = bytes(raw[start : start + need]) + b"\0" * (count * stride - need)
    dtype = np.dtype({**CUSTOM_POINT_FIELDS, "itemsize": stride}).newbyteorder(order)
    return stamp, timebase, np.frombuffer(body, dtype, count=count)


class BagDrive:
    """One point-cloud topic of a bag as a drive (module docstring): `len`, `read`, `scan_time`, `scan_name`."""

    has_labels = False
    static_mesh = None
    poses = None

    def __init__(self, path: str | os.PathLike, topic: str | None = None, scan_period: float = 0.1):
        self.path = Path(path)
        if not self.path.exists():
            raise DataError(f"{self.path}: no such file or folder")
        self.name = self.path.stem if self.path.is_file() else self.path.name
        self.scan_period = scan_period
        self._reader = self._open(bag_paths(self.path))
        try:
            self.topic, self.msgtype = self._pick_topic(topic)
            self.connections = [c for c in self._reader.connections if c.topic == self.topic]
            self.livox = self.msgtype in LIVOX_CUSTOM_MSGS
            self._stream, self._next = None, 0  # message stream and the index of the message it yields next
            self._stamps: dict[int, float] = {}
            if self.livox:
                self._groups, stamps = self._livox_scans()
                self._stamps = {i: stamps[start] * 1e-9 for i, (start, _) in enumerate(self._groups)}
            else:
                self._groups = [(i, 1) for i in range(sum(c.msgcount for c in self.connections))]
            if not self._groups:
                raise DataError(f"{self.path}: topic {self.topic} holds no messages")
        except BaseException:
            self.close()
            raise

    def _open(self, paths: list[Path]):
        from rosbags.highlevel import AnyReader

        ros1 = all(p.suffix == ".bag" for p in paths)
        try:
            reader = AnyReader(paths, default_typestore=typestore(ros1=ros1))
            reader.open()
        except Exception as error:  # rosbags' reader errors, sqlite's, mcap's, OSError
            raise DataError(
                f"{self.path}: cannot read the bag ({_one_line(error)}); if the recording was cut short, repair "
                "it with `rosbag reindex` (ROS 1) or `ros2 bag reindex` (ROS 2), or record it again"
            ) from None
        return reader

    def _pick_topic(self, topic: str | None) -> tuple[str, str]:
        topics = {name: info.msgtype for name, info in self._reader.topics.items()}
        clouds = {name: msgtype for name, msgtype in topics.items() if msgtype in POINT_CLOUD_TYPES}
        listed = ", ".join(clouds) or "none"
        if topic is not None:
            if topic not in topics:
                raise DataError(f"{self.path}: no topic {topic}; its point-cloud topics: {listed}")
            if topic not in clouds:
                raise DataError(
                    f"{self.path}: topic {topic} carries {topics[topic]}, not PointCloud2 or Livox CustomMsg; "
                    f"its point-cloud topics: {listed}"
                )
            return topic, clouds[topic]
        if len(clouds) == 1:
            return next(iter(clouds.items()))
        if clouds:
            raise DataError(f"{self.path}: several point-cloud topics ({listed}); pick one with --topic")
        others = ", ".join(f"{name} ({msgtype})" for name, msgtype in topics.items()) or "no topics"
        raise DataError(
            f"{self.path}: no sensor_msgs/PointCloud2 or Livox CustomMsg topic ({others}); "
            "record the LiDAR driver's point-cloud topic"
        )

    def _livox_scans(self) -> tuple[list[tuple[int, int]], np.ndarray]:
        """One pass over the topic's headers: (first message, message count) of each scan, and each message's
        header stamp (ns). Messages merge while their timebase stays in one scan period (module docstring)."""
        stamps, timebases = [], []
        for k, (_, _, raw) in enumerate(self._reader.messages(connections=self.connections)):
            try:
                stamp, timebase, _, _ = _custom_msg_prefix(raw, self._reader.is2)
            except (ValueError, struct.error) as error:
                raise DataError(f"{self.path}: message {k} on {self.topic} is no CustomMsg ({error})") from None
            stamps.append(stamp)
            timebases.append(timebase)
        stamps, timebases = np.array(stamps, np.int64), np.array(timebases, np.uint64).astype(np.int64)
        # A driver without a synchronised clock can send one timebase for all: the header stamps then, else one
        # message a scan.
        for times in (timebases, stamps):
            if len(times) < 2 or np.ptp(times) > 0:
                break
        else:
            times = np.arange(len(stamps), dtype=np.int64) * int(round(self.scan_period * 1e9))
        period = int(round(self.scan_period * 1e9))
        bins = (times - times[:1] + period // 100) // period
        starts = np.flatnonzero(np.r_[True, bins[1:] != bins[:-1]]) if len(bins) else np.zeros(0, int)
        counts = np.diff(np.r_[starts, len(bins)])
        return [(int(s), int(c)) for s, c in zip(starts, counts, strict=True)], stamps

    def __len__(self) -> int:
        return len(self._groups)

    def scan_name(self, index: int) -> str:
        return f"{index:06d}"

    def labels(self, index: int) -> None:
        return None

    def scan_time(self, index: int) -> float | None:
        """Scan `index`'s header stamp in seconds (after `read(index)` for PointCloud2 topics)."""
        return self._stamps.get(index)

    def _messages(self, first: int, count: int) -> list[tuple[object, bytes]]:
        """(connection, raw bytes) of messages first .. first+count-1, from the stream (restarted if behind)."""
        if self._stream is None or first < self._next:
            if self._stream is not None:
                self._stream.close()
            self._stream, self._next = self._reader.messages(connections=self.connections), 0
        taken = []
        try:
            while self._next < first + count:
                connection, _, raw = next(self._stream)
                if self._next >= first:
                    taken.append((connection, raw))
                self._next += 1
        except StopIteration:
            self._stream = None
            raise DataError(
                f"{self.path}: topic {self.topic} ends after {self._next} messages, its index lists "
                f"{self._groups[-1][0] + self._groups[-1][1]}; the bag may be damaged"
            ) from None
        except Exception as error:
            self._stream = None
            problem = _one_line(error)
            raise DataError(f"{self.path}: message {self._next} on {self.topic} is unreadable ({problem})") from None
        return taken

    def read(self, index: int) -> tuple[np.ndarray, np.ndarray | None]:
        """Scan `index`: (N,3) float64 sensor-frame points and (N,) float64 per-point times or None."""
        if not 0 <= index < len(self):
            raise IndexError(f"scan {index} out of range: {self.path} topic {self.topic} holds {len(self)} scans")
        first, count = self._groups[index]
        messages = self._messages(first, count)
        if not self.livox:
            connection, raw = messages[0]
            try:
                msg = self._reader.deserialize(raw, connection.msgtype)
                self._stamps[index] = msg.header.stamp.sec + msg.header.stamp.nanosec * 1e-9
                return decode_pointcloud2(msg)
            except Exception as error:
                raise DataError(f"{self.path}: message {first} on {self.topic}: {_one_line(error)}") from None
        parts, times = [], []
        for k, (connection, raw) in enumerate(messages):
            _, timebase, points = self._custom_points(raw, connection, first + k)
            parts.append(np.column_stack([points["x"], points["y"], points["z"]]).astype(np.float64))
            times.append(timebase + points["offset_time"].astype(np.int64))
        stamps = np.concatenate(times)
        return np.concatenate(parts), relative_times(stamps)

    def _custom_points(self, raw, connection, k: int) -> tuple[int, int, np.ndarray]:
        """A CustomMsg's (stamp, timebase, points): straight from its bytes, or through rosbags' deserializer with
        the bag's own definition where the bytes hold another layout."""
        try:
            return decode_custom_msg(raw, self._reader.is2)
        except (ValueError, struct.error):
            pass
        try:
            msg = self._reader.deserialize(raw, connection.msgtype)
        except Exception as error:
            raise DataError(f"{self.path}: message {k} on {self.topic}: {_one_line(error)}") from None
        points = np.zeros(len(msg.points), np.dtype(CUSTOM_POINT_FIELDS))
        for name in ("offset_time", "x", "y", "z"):
            points[name] = [getattr(p, name) for p in msg.points]
        stamp = msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec
        return stamp, int(msg.timebase), points

    def close(self) -> None:
        """Close the bag (the drive reads nothing after)."""
        reader, self._reader = getattr(self, "_reader", None), None
        if reader is not None:
            with suppress(Exception):
                reader.close()

    def __del__(self):
        self.close()
