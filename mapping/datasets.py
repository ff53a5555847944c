"""Drives as the pipeline reads them: SemanticKITTI sequences, ROS bags, DynamicMap folders and every kiss-icp
dataloader, one interface.

`open_drive(path, dataloader=None, sequence=None, topic=None, scan_period=0.1)` returns a `Drive`: `len(drive)`
scans, `drive.read(i)` gives (N,3) float64 sensor-frame points in file order (rows with NaN/inf included, the
pipeline masks them) and per-point timestamps or None; `labels(i)` (SemanticKITTI only, for evaluation) the (N,)
uint32 labels of the same rows; `poses` (K,4,4) world <- sensor ground truth where the data has it;
`scan_time(i)` scan i's time in seconds where the data has it (after `read(i)`), else None;
`scan_name(i)` the stem the pipeline names per-scan outputs after. A drive whose `prefers_given_poses` is true
(DynamicMap) has its `poses` used rather than KISS-ICP's unless `data.gt_poses` says otherwise.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from mapping.io.dynamicmap import DynamicMapDrive, is_dynamicmap_folder
from mapping.io.rosbag import BagDrive, is_bag
from mapping.io.semantic_kitti import SemanticKittiSequence, read_labels, read_scan, read_times, root_sequences
from mosmap_common import DataError


class SemanticKittiDrive:
    """A SemanticKITTI sequence folder (DIR/velodyne, optional labels/, poses.txt + calib.txt, times.txt)."""

    def __init__(self, path: str | os.PathLike, sequence: str | None = None):
        self.sequence = SemanticKittiSequence(path, sequence or _only_sequence(Path(path)), nonfinite="keep")
        self.folder = self.sequence.folder
        self.name = Path(path).name if sequence is None else f"{Path(path).name}-{self.folder.name}"
        if len(self.sequence) == 0:
            raise DataError(f"{self.sequence.velodyne_dir}: no .bin scans")
        self.times = self._scan_times()

    def _scan_times(self) -> np.ndarray | None:
        """times.txt's (K,) seconds, one a scan; None without the file, a DataError when it has another count."""
        path = self.folder / "times.txt"
        if not path.is_file():
            return None
        times = read_times(path)
        if len(times) != len(self.sequence):
            raise DataError(f"{path}: {len(times)} times but {self.sequence.velodyne_dir} holds {len(self)} scans")
        return times

    def __len__(self) -> int:
        return len(self.sequence)

    def scan_name(self, index: int) -> str:
        return self.sequence.scan_file(index).stem

    def read(self, index: int) -> tuple[np.ndarray, np.ndarray | None]:
        points = read_scan(self.sequence.scan_file(index), nonfinite="keep")[:, :3].astype(np.float64)
        return points, self.sequence.point_times(index)

    def labels(self, index: int) -> np.ndarray | None:
        path, scan_file = self.sequence.label_file(index), self.sequence.scan_file(index)
        if not path.is_file():
            return None
        return read_labels(path, scan_file.stat().st_size // 16, scan_file)

    @property
    def has_labels(self) -> bool:
        return self.sequence.labels_dir.is_dir()

    @property
    def poses(self) -> np.ndarray | None:
        if not (self.folder / "poses.txt").is_file():
            return None
        return self.sequence.poses

    def scan_time(self, index: int) -> float | None:
        return None if self.times is None else float(self.times[index])

    @property
    def static_mesh(self) -> Path | None:
        """The simulator's ground-truth static mesh, where the drive has one."""
        path = self.folder / "static_mesh.ply"
        return path if path.is_file() else None


def _only_sequence(path: Path) -> str | None:
    """The sequence to open at `path` when none is named: None for a sequence folder, a root's only one;
    a DataError listing them for a root with several (running just 00 silently would surprise)."""
    if (path / "velodyne").is_dir():
        return None
    names = root_sequences(path)
    if len(names) > 1:
        raise DataError(f"{path} holds sequences {', '.join(names)}: pass --sequence NN")
    return names[0] if names else None


class KissICPDrive:
    """Any kiss-icp 1.3 dataloader (`kiss_icp.datasets.dataset_factory`): generic folders, rosbag, mcap, ..."""

    def __init__(self, path: str | os.PathLike, dataloader: str, sequence: str | None = None):
        from kiss_icp.datasets import available_dataloaders, dataset_factory

        if dataloader not in available_dataloaders():
            raise DataError(
                f"{path}: unknown dataloader {dataloader!r}; kiss-icp has {', '.join(available_dataloaders())}"
            )
        try:
            self.dataset = dataset_factory(dataloader=dataloader, data_dir=Path(path), sequence=sequence)
        except Exception as error:
            raise DataError(f"{path}: kiss-icp's {dataloader} dataloader cannot open it ({error})") from None
        self.name = Path(path).name if sequence is None else f"{Path(path).name}-{sequence}"
        if len(self.dataset) == 0:
            raise DataError(f"{path}: the {dataloader} dataloader found no scans")

    def __len__(self) -> int:
        return len(self.dataset)

    def scan_name(self, index: int) -> str:
        return f"{index:06d}"

    def read(self, index: int) -> tuple[np.ndarray, np.ndarray | None]:
        frame = self.dataset[index]
        points, timestamps = frame if isinstance(frame, tuple) else (frame, None)
        points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        timestamps = None if timestamps is None or np.size(timestamps) == 0 else np.asarray(timestamps, np.float64)
        return points, timestamps

    def labels(self, index: int) -> None:
        return None

    def scan_time(self, index: int) -> float | None:
        """The dataloader's frame timestamp of scan `index` (kitti, tum, ouster, rosbag, mcap), None without one.

        Streaming readers (rosbag, mcap) append a timestamp a read, so after read(index) it is their last."""
        frames_timestamps = getattr(self.dataset, "get_frames_timestamps", None)
        stamps = [] if frames_timestamps is None else np.asarray(frames_timestamps(), np.float64).reshape(-1)
        if len(stamps) == len(self):
            return float(stamps[index])
        return float(stamps[-1]) if len(stamps) else None

    has_labels = False
    static_mesh = None

    @property
    def poses(self) -> np.ndarray | None:
        poses = getattr(self.dataset, "gt_poses", None)
        return None if poses is None else np.asarray(poses, dtype=np.float64)


BAG_DATALOADERS = ("rosbag", "mcap")  # read by mapping.io.rosbag, not kiss-icp's loaders of the same names


def open_drive(
    path: str | os.PathLike,
    dataloader: str | None = None,
    sequence: str | None = None,
    topic: str | None = None,
    scan_period: float = 0.1,
):
    """The drive at `path`: a bag for dataloader rosbag or mcap (`topic`, and `scan_period` to merge Livox
    packets: mapping.io.rosbag), any other kiss-icp dataloader by name; without one a SemanticKITTI sequence
    folder or root, a DynamicMap sequence folder (DIR/pcd/*.pcd) or a bag (.bag, .mcap, .db3, ROS 2 folder)."""
    path = Path(path)
    if not path.exists():
        raise DataError(f"{path}: no such file or folder")
    recognised = _is_semantic_kitti(path) or is_dynamicmap_folder(path)
    if dataloader in BAG_DATALOADERS or (dataloader is None and not recognised and is_bag(path)):
        return BagDrive(path, topic, scan_period)
    if topic is not None:
        raise DataError(f"{path}: --topic {topic} is for bags (--dataloader rosbag or mcap)")
    if dataloader is not None:
        return KissICPDrive(path, dataloader, sequence)
    if _is_semantic_kitti(path):
        return SemanticKittiDrive(path, sequence)
    if is_dynamicmap_folder(path):
        return DynamicMapDrive(path)
    raise DataError(
        f"{path}: not a SemanticKITTI sequence (DIR/velodyne) or root (DIR/sequences/NN), a DynamicMap folder "
        "(DIR/pcd/*.pcd) or a bag (.bag, .mcap, ROS 2 bag folder); for other data name a kiss-icp dataloader with "
        "--dataloader (e.g. generic for a folder of .bin/.pcd/.ply)"
    )


def _is_semantic_kitti(path: Path) -> bool:
    return (path / "velodyne").is_dir() or (path / "sequences").is_dir()
