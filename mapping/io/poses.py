"""Trajectory files: KITTI (3x4 row-major per line) and TUM (`t x y z qx qy qz qw` per line).

Poses are (K,4,4) float64 homogeneous transforms world <- frame, metres.
"""

import os

import numpy as np
from scipy.spatial.transform import Rotation

from mosmap_common import DataError, existing_file, write_text_atomic


def _numeric_rows(path: str | os.PathLike, width: int, what: str) -> list[tuple[int, np.ndarray]]:
    """(line number, values) for every non-blank, non-comment line of a text table with `width` numbers."""
    path = existing_file(path, what)
    rows = []
    for number, line in enumerate(path.read_text().splitlines(), start=1):
        text = line.strip()
        if not text or text.startswith("#"):
            continue
        tokens = text.replace(",", " ").split()
        if len(tokens) != width:
            raise DataError(f"{path}:{number}: expected {width} numbers in a {what} line, found {len(tokens)}")
        try:
            values = np.array([float(token) for token in tokens])
        except ValueError:
            raise DataError(f"{path}:{number}: a {what} line holds a value that is not a number: {text!r}") from None
        if not np.all(np.isfinite(values)):
            raise DataError(f"{path}:{number}: a {what} line holds NaN or inf")
        rows.append((number, values))
    return rows


def _check_poses(poses: np.ndarray) -> np.ndarray:
    poses = np.asarray(poses, dtype=np.float64)
    if poses.ndim != 3 or poses.shape[1:] != (4, 4):
        raise ValueError(f"poses must have shape (K,4,4), got {poses.shape}")
    return poses


def read_kitti_poses(path: str | os.PathLike) -> np.ndarray:
    """Read a KITTI pose file (12 numbers a line: the top 3x4 of each pose) as (K,4,4) float64."""
    rows = _numeric_rows(path, 12, "KITTI pose")
    poses = np.tile(np.eye(4), (len(rows), 1, 1))
    for k, (_, values) in enumerate(rows):
        poses[k, :3, :4] = values.reshape(3, 4)
    return poses


def write_kitti_poses(path: str | os.PathLike, poses: np.ndarray) -> None:
    """Write (K,4,4) poses as a KITTI pose file (12 numbers a line, single spaces)."""
    poses = _check_poses(poses)
    lines = [" ".join(f"{v:.9e}" for v in pose[:3, :4].ravel()) for pose in poses]
    write_text_atomic(path, "".join(line + "\n" for line in lines))


def read_tum_poses(path: str | os.PathLike) -> tuple[np.ndarray, np.ndarray]:
    """Read a TUM trajectory: timestamps (K,) seconds and poses (K,4,4) float64."""
    rows = _numeric_rows(path, 8, "TUM pose")
    timestamps = np.array([values[0] for _, values in rows], dtype=np.float64)
    poses = np.tile(np.eye(4), (len(rows), 1, 1))
    for k, (number, values) in enumerate(rows):
        quaternion = values[4:8]
        if np.linalg.norm(quaternion) < 1e-9:
            raise DataError(f"{path}:{number}: TUM pose line has a zero quaternion")
        poses[k, :3, :3] = Rotation.from_quat(quaternion).as_matrix()
        poses[k, :3, 3] = values[1:4]
    return timestamps, poses


def write_tum_poses(path: str | os.PathLike, poses: np.ndarray, timestamps: np.ndarray) -> None:
    """Write (K,4,4) poses with (K,) timestamps (seconds) as a TUM trajectory."""
    poses = _check_poses(poses)
    timestamps = np.asarray(timestamps, dtype=np.float64).reshape(-1)
    if len(timestamps) != len(poses):
        raise ValueError(f"{len(timestamps)} timestamps for {len(poses)} poses")
    quaternions = Rotation.from_matrix(poses[:, :3, :3]).as_quat()
    lines = [
        " ".join(f"{v:.9f}" for v in (t, *pose[:3, 3], *q))
        for t, pose, q in zip(timestamps, poses, quaternions, strict=True)
    ]
    write_text_atomic(path, "# timestamp x y z qx qy qz qw\n" + "".join(line + "\n" for line in lines))


def interpolate_poses(pose_times: np.ndarray, poses: np.ndarray, times: np.ndarray) -> np.ndarray:
    """Poses (N,4,4) at `times` (N,) seconds from (K,4,4) `poses` at sorted `pose_times` (K,).

    Translation is linear and rotation spherical-linear between the two neighbouring poses; outside
    the span the first or last pair is extrapolated at constant velocity (K >= 2), which is how a
    sweep that starts before the first pose is deskewed.
    """
    pose_times = np.asarray(pose_times, dtype=np.float64)
    poses = _check_poses(poses)
    times = np.asarray(times, dtype=np.float64)
    if len(poses) < 2:
        raise ValueError("interpolating poses needs at least two of them")
    index = np.clip(np.searchsorted(pose_times, times, side="right") - 1, 0, len(poses) - 2)
    fraction = (times - pose_times[index]) / (pose_times[index + 1] - pose_times[index])
    start = Rotation.from_matrix(poses[index, :3, :3])
    relative = (start.inv() * Rotation.from_matrix(poses[index + 1, :3, :3])).as_rotvec()
    out = np.tile(np.eye(4), (len(times), 1, 1))
    out[:, :3, :3] = (start * Rotation.from_rotvec(relative * fraction[:, None])).as_matrix()
    out[:, :3, 3] = poses[index, :3, 3] + (poses[index + 1, :3, 3] - poses[index, :3, 3]) * fraction[:, None]
    return out
