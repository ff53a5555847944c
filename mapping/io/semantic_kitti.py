"""SemanticKITTI sequences: scans, labels, calibration, times and poses.

Layout of a sequence folder (`<root>/sequences/<seq>/`, or any folder laid out the same way):
    velodyne/NNNNNN.bin   float32 (N,4): x y z intensity, metres, LiDAR frame
    labels/NNNNNN.label   uint32 (N,): semantic class in the low 16 bits, instance id in the high 16
    calib.txt             `KEY: v1 ... v12` lines; Tr maps LiDAR -> left camera
    poses.txt             KITTI poses of the left camera (world_cam <- cam), one 3x4 a line
    times.txt             one timestamp (seconds) a scan
"""

import os
import warnings
from pathlib import Path

import numpy as np

from mapping.io.poses import read_kitti_poses, write_kitti_poses
from mosmap_common import DataError, atomic_path, existing_file, write_text_atomic

__all__ = [
    "DataError",
    "SemanticKittiSequence",
    "camera_to_lidar_poses",
    "is_ignored",
    "is_moving",
    "lidar_to_camera_poses",
    "read_calib",
    "read_labels",
    "read_scan",
    "read_times",
    "root_sequences",
    "semantic_class",
    "write_calib",
    "write_labels",
    "write_scan",
    "write_sequence_poses",
    "write_sequence_scan",
    "write_times",
]

STATIC_LABEL = 9  # SemanticKITTI's label code of "static" points (road); not the training target mos.metrics.STATIC
MOVING_LABEL = 251  # "moving car": the code the pipeline writes for every moving point
MOVING_CLASSES = range(251, 260)
# car, bicycle, bus, motorcycle, on-rails, truck, other-vehicle, person, bicyclist, motorcyclist (at rest)
MOVABLE_CLASSES = (10, 11, 13, 15, 16, 18, 20, 30, 31, 32)
NONFINITE_POLICIES = ("drop", "error", "keep")


def _records(path: str | os.PathLike, dtype: type, width: int, what: str, layout: str) -> np.ndarray:
    """A binary file of fixed-size records as (N,) or (N,width) `dtype`; a partial record is a DataError."""
    path = existing_file(path, what)
    size, record = path.stat().st_size, np.dtype(dtype).itemsize * width
    if size % record:
        raise DataError(
            f"{path}: size {size} bytes is not a multiple of {record} ({layout}); "
            f"file is truncated or not a {what} file"
        )
    values = np.fromfile(path, dtype=dtype)
    return values.reshape(-1, width) if width > 1 else values


def _raw_scan(path: str | os.PathLike) -> np.ndarray:
    """A .bin file as float32 (N,4), every row kept."""
    return _records(path, np.float32, 4, "scan", "4 float32 a point")


def _finite_rows(points: np.ndarray, path: str | os.PathLike, nonfinite: str) -> np.ndarray:
    """Boolean (N,) mask of rows whose x y z are finite; warns with the count or raises per `nonfinite`."""
    if nonfinite not in NONFINITE_POLICIES:
        raise ValueError(f"nonfinite must be one of {NONFINITE_POLICIES}, got {nonfinite!r}")
    finite = np.isfinite(points[:, :3]).all(axis=1)
    bad = int(len(finite) - finite.sum())
    if nonfinite == "keep":
        return np.ones(len(finite), bool)
    if bad and nonfinite == "error":
        raise DataError(f"{path}: {bad} of {len(finite)} points have NaN or inf coordinates")
    if bad:
        warnings.warn(f"{path}: dropped {bad} of {len(finite)} points with NaN or inf coordinates", stacklevel=3)
    return finite


def read_scan(path: str | os.PathLike, nonfinite: str = "drop") -> np.ndarray:
    """Read a KITTI .bin scan as float32 (N,4) x y z intensity.

    Rows with NaN/inf coordinates are dropped with a warning giving their count (`nonfinite="drop"`),
    make a DataError (`nonfinite="error"`) or are kept (`nonfinite="keep"`, every row in file order). An empty
    file is a scan without points, with a warning.
    """
    points = _raw_scan(path)
    if len(points) == 0:
        warnings.warn(f"{path}: empty scan (0 points)", stacklevel=2)
    return points[_finite_rows(points, path, nonfinite)]


def write_scan(path: str | os.PathLike, points: np.ndarray) -> None:
    """Write (N,4) x y z intensity or (N,3) x y z (intensity 0) as a KITTI .bin, atomically."""
    points = np.asarray(points)
    if points.ndim != 2 or points.shape[1] not in (3, 4):
        raise ValueError(f"points must have shape (N,3) or (N,4), got {points.shape}")
    if points.shape[1] == 3:
        points = np.concatenate([points, np.zeros((len(points), 1))], axis=1)
    with atomic_path(path) as tmp:
        np.ascontiguousarray(points, dtype=np.float32).tofile(tmp)


def read_labels(
    path: str | os.PathLike, num_points: int | None = None, scan_path: str | os.PathLike | None = None
) -> np.ndarray:
    """Read a .label file as uint32 (N,); with `num_points`, a count that differs is a DataError."""
    labels = _records(path, np.uint32, 1, "label", "one uint32 a point")
    if num_points is not None and len(labels) != num_points:
        against = f"its scan {scan_path}" if scan_path is not None else "the scan"
        raise DataError(f"{path}: {len(labels)} labels but {against} has {num_points} points")
    return labels


def write_labels(path: str | os.PathLike, labels: np.ndarray) -> None:
    """Write (N,) labels as a uint32 .label file, atomically."""
    labels = np.asarray(labels)
    if labels.ndim != 1:
        raise ValueError(f"labels must have shape (N,), got {labels.shape}")
    with atomic_path(path) as tmp:
        np.ascontiguousarray(labels, dtype=np.uint32).tofile(tmp)


def semantic_class(labels: np.ndarray) -> np.ndarray:
    """The semantic class of each label (the low 16 bits)."""
    return np.asarray(labels, dtype=np.uint32) & 0xFFFF


def is_moving(labels: np.ndarray) -> np.ndarray:
    """Boolean mask of labels whose class is a SemanticKITTI moving class (251..259)."""
    classes = semantic_class(labels)
    return (classes >= MOVING_CLASSES.start) & (classes < MOVING_CLASSES.stop)


def is_ignored(labels: np.ndarray) -> np.ndarray:
    """Boolean mask of labels that are unlabeled or outlier (classes 0 and 1)."""
    return semantic_class(labels) <= 1


def moving_targets(labels: np.ndarray, movable: bool = False) -> np.ndarray:
    """SemanticKITTI labels (N,) -> (N,) int8 MOS targets: 1 moving, 0 static, -1 ignored (classes 0-1).

    `movable`: static points of a movable class at rest (MOVABLE_CLASSES) get 2 (mos.metrics.STATIC_MOVABLE).
    """
    targets = is_moving(labels).astype(np.int8)
    if movable:
        targets[np.isin(semantic_class(labels), MOVABLE_CLASSES)] = 2
    targets[is_ignored(labels)] = -1
    return targets


def read_calib(path: str | os.PathLike) -> dict[str, np.ndarray]:
    """Read a KITTI calib.txt as {key: (4,4) float64}; 3x4 matrices get a [0 0 0 1] row."""
    path = existing_file(path, "calibration")
    calib = {}
    for number, line in enumerate(path.read_text().splitlines(), start=1):
        if not line.strip():
            continue
        key, sep, rest = line.partition(":")
        if not sep:
            raise DataError(f"{path}:{number}: expected 'KEY: values', got {line!r}")
        if key.strip() == "calib_time":
            continue
        try:
            values = np.array([float(v) for v in rest.split()])
        except ValueError:
            raise DataError(f"{path}:{number}: {key.strip()} holds a value that is not a number") from None
        if len(values) not in (12, 16):
            raise DataError(f"{path}:{number}: {key.strip()} has {len(values)} numbers, expected 12 (3x4) or 16 (4x4)")
        matrix = np.eye(4)
        matrix[: len(values) // 4] = values.reshape(-1, 4)
        calib[key.strip()] = matrix
    return calib


def write_calib(path: str | os.PathLike, calib: dict[str, np.ndarray]) -> None:
    """Write {key: (4,4) or (3,4)} as KITTI calib.txt (the top 3x4 of each, single spaces)."""
    lines = []
    for key, matrix in calib.items():
        matrix = np.asarray(matrix, dtype=np.float64)
        if matrix.shape not in ((3, 4), (4, 4)):
            raise ValueError(f"calibration {key} must be (3,4) or (4,4), got {matrix.shape}")
        lines.append(f"{key}: " + " ".join(f"{v:.12e}" for v in matrix[:3].ravel()))
    write_text_atomic(path, "".join(line + "\n" for line in lines))


def read_times(path: str | os.PathLike) -> np.ndarray:
    """Read times.txt as (K,) float64 seconds."""
    path = existing_file(path, "times")
    times = []
    for number, line in enumerate(path.read_text().splitlines(), start=1):
        if not line.strip():
            continue
        try:
            times.append(float(line))
        except ValueError:
            raise DataError(f"{path}:{number}: expected one timestamp in seconds, got {line.strip()!r}") from None
    return np.array(times, dtype=np.float64)


def write_times(path: str | os.PathLike, times: np.ndarray) -> None:
    """Write (K,) seconds as times.txt (KITTI's `%e` style, one a line)."""
    write_text_atomic(path, "".join(f"{t:.6e}\n" for t in np.asarray(times, dtype=np.float64).reshape(-1)))


def camera_to_lidar_poses(camera_poses: np.ndarray, tr: np.ndarray) -> np.ndarray:
    """KITTI camera-frame poses (K,4,4) to LiDAR poses world <- LiDAR: inv(Tr) @ P_cam @ Tr."""
    return np.linalg.inv(tr) @ camera_poses @ tr


def lidar_to_camera_poses(lidar_poses: np.ndarray, tr: np.ndarray) -> np.ndarray:
    """LiDAR poses (K,4,4) to KITTI camera-frame poses: Tr @ P_velo @ inv(Tr)."""
    return tr @ lidar_poses @ np.linalg.inv(tr)


def root_sequences(root: str | os.PathLike) -> list[str]:
    """Sorted names of a SemanticKITTI root's sequences: the folders ROOT/sequences/NN that hold velodyne/."""
    folder = Path(root) / "sequences"
    return sorted(d.name for d in folder.iterdir() if (d / "velodyne").is_dir()) if folder.is_dir() else []


class SemanticKittiSequence:
    """One SemanticKITTI sequence: `SemanticKittiSequence(path)[i]` is scan i's (N,4) points.

    `path` is a sequence folder itself (`path/velodyne/*.bin`, labels optional in `path/labels/`, as
    KITTI's downloads and ../shared/data are laid out) or a SemanticKITTI root, whose
    `path/sequences/00` is opened; `sequence="07"` opens `path/sequences/07`. Points with NaN/inf
    coordinates are handled per `nonfinite` ("drop" or "error"); `labels(i)` drops the same rows, so
    scan and labels always match.
    """

    def __init__(self, path: str | os.PathLike, sequence: str | None = None, nonfinite: str = "drop") -> None:
        path = Path(path)
        if sequence is None and (path / "velodyne").is_dir():
            self.folder = path
        else:
            self.folder = path / "sequences" / str(sequence or "00").zfill(2)
        self.velodyne_dir = self.folder / "velodyne"
        self.labels_dir = self.folder / "labels"
        if not self.velodyne_dir.is_dir():
            expected = "<sequence>/velodyne or <root>/sequences/<seq>/velodyne"
            raise DataError(f"{self.velodyne_dir}: scan folder not found (expected {expected})")
        if nonfinite not in NONFINITE_POLICIES:
            raise ValueError(f"nonfinite must be one of {NONFINITE_POLICIES}, got {nonfinite!r}")
        self.nonfinite = nonfinite
        self.scan_files = sorted(self.velodyne_dir.glob("*.bin"))

    def __len__(self) -> int:
        return len(self.scan_files)

    def __getitem__(self, index: int) -> np.ndarray:
        return self.scan(index)

    def scan_file(self, index: int) -> Path:
        """Path of scan `index`'s .bin (negative indices count from the end); IndexError naming the count."""
        if not -len(self) <= index < len(self):
            raise IndexError(f"scan {index} out of range: {self.velodyne_dir} holds {len(self)} scans")
        return self.scan_files[index]

    def label_file(self, index: int) -> Path:
        """Path of scan `index`'s labels/NNNNNN.label (which may not exist)."""
        return self.labels_dir / (self.scan_file(index).stem + ".label")

    def scan(self, index: int) -> np.ndarray:
        """Scan `index` as float32 (N,4) x y z intensity, LiDAR frame."""
        return read_scan(self.scan_file(index), self.nonfinite)

    def labels(self, index: int) -> np.ndarray:
        """Labels of scan `index` as uint32 (N,), checked against the scan's point count."""
        raw = _raw_scan(self.scan_file(index))
        labels = read_labels(self.label_file(index), len(raw), self.scan_file(index))
        return self._rows_kept(index, raw, labels)

    def point_times(self, index: int) -> np.ndarray | None:
        """Per-point times of scan `index`, (N,) float seconds since its sweep began, rows matching `scan(index)`.

        Read from timestamps/NNNNNN.npy (written by `mosmap simulate`); None where the sequence has none.
        """
        path = self.folder / "timestamps" / (self.scan_file(index).stem + ".npy")
        if not path.is_file():
            return None
        try:
            times = np.load(path, allow_pickle=False)
        except (OSError, ValueError) as error:
            raise DataError(f"{path}: not a readable .npy array ({error})") from None
        raw = _raw_scan(self.scan_file(index))
        if times.ndim != 1 or len(times) != len(raw):
            raise DataError(f"{path}: {times.size} timestamps but {self.scan_file(index)} has {len(raw)} points")
        return self._rows_kept(index, raw, times)

    def _rows_kept(self, index: int, raw: np.ndarray, values: np.ndarray) -> np.ndarray:
        """`values`, one per point of scan `index`'s file (`raw`), restricted to the rows `scan(index)` keeps."""
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # scan(index) reports the dropped rows once
            return values[_finite_rows(raw, self.scan_file(index), self.nonfinite)]

    @property
    def calibration(self) -> dict[str, np.ndarray]:
        """calib.txt's matrices by name, each (4,4) (e.g. "Tr": LiDAR -> camera)."""
        return read_calib(self.folder / "calib.txt")

    @property
    def timestamps(self) -> np.ndarray:
        """(K,) seconds, one a scan, from times.txt."""
        return read_times(self.folder / "times.txt")

    @property
    def poses(self) -> np.ndarray:
        """(K,4,4) LiDAR poses world <- LiDAR, converted from the camera-frame poses.txt with calib's Tr."""
        path = self.folder / "poses.txt"
        existing_file(path, "poses")
        calib = self.calibration
        if "Tr" not in calib:
            raise DataError(f"{self.folder / 'calib.txt'}: no Tr (LiDAR -> camera) entry")
        poses = read_kitti_poses(path)
        if len(poses) != len(self):
            raise DataError(f"{path}: {len(poses)} poses but {self.velodyne_dir} has {len(self)} scans")
        return camera_to_lidar_poses(poses, calib["Tr"])


def write_sequence_scan(
    folder: str | os.PathLike, index: int, points: np.ndarray, labels: np.ndarray | None = None
) -> None:
    """Write scan `index` (and its labels) into a sequence folder as velodyne/NNNNNN.bin and labels/NNNNNN.label."""
    folder = Path(folder)
    if labels is not None and len(labels) != len(points):
        raise ValueError(f"{len(labels)} labels for {len(points)} points")
    write_scan(folder / "velodyne" / f"{index:06d}.bin", points)
    if labels is not None:
        write_labels(folder / "labels" / f"{index:06d}.label", labels)


def write_sequence_poses(folder: str | os.PathLike, lidar_poses: np.ndarray, tr: np.ndarray) -> None:
    """Write LiDAR poses (K,4,4) world <- LiDAR as the camera-frame poses.txt that calib's Tr turns back into them."""
    write_kitti_poses(Path(folder) / "poses.txt", lidar_to_camera_poses(np.asarray(lidar_poses, dtype=np.float64), tr))
