"""KISS-ICP odometry as MapMOS uses it: pose, deskewed scan and downsampled points for the local map.

A thin layer over `kiss_icp.kiss_icp.KissICP` (1.3): the registration, adaptive threshold and KISS-ICP's
own voxel map are KISS-ICP's; this layer adds what the MOS pipeline needs from each scan and KISS-ICP's
`register_frame` does not return (the 0.5-voxel downsampled frame that goes into the map, and which
input points survived the range crop), and it guards deskewing: KISS-ICP normalises timestamps by
their spread, so constant timestamps give NaN motion (and an abort inside Sophus); such scans, and
scans without timestamps, are registered without deskewing.
"""

import os
from dataclasses import dataclass

import numpy as np
from kiss_icp.config import KISSConfig
from kiss_icp.kiss_icp import KissICP
from kiss_icp.preprocess import Preprocessor
from kiss_icp.voxelization import voxel_down_sample
from pydantic import BaseModel, ConfigDict, Field, model_validator

from mapping.io.poses import write_kitti_poses, write_tum_poses
from mosmap_common import within_range


class OdometryConfig(BaseModel):
    """Odometry settings; the defaults are MapMOS's (KITTI-style spinning LiDAR, 10 Hz).

    Livox and other solid-state sensors (small field of view, non-repetitive pattern, no sweep) track
    better with a finer map and shorter range, and have no sweep to deskew, for example
    `OdometryConfig(voxel_size=0.25, max_range=50.0, min_range=1.0, deskew=False)` (0.2-0.3 m voxels;
    KISS-ICP users report Livox drift with the 0.5-1 m default).
    Deskewing needs per-point timestamps; it is off by default, as in MapMOS.
    """

    model_config = ConfigDict(extra="forbid", frozen=True)

    min_range: float = Field(3.0, ge=0.0, description="points closer than this (metres) are dropped")
    max_range: float = Field(100.0, gt=0.0, description="points farther than this (metres) are dropped")
    deskew: bool = Field(False, description="motion-compensate scans that carry per-point timestamps")
    voxel_size: float = Field(0.5, gt=0.0, description="KISS-ICP map voxel (metres)")
    max_points_per_voxel: int = Field(20, ge=1)
    initial_threshold: float = Field(2.0, gt=0.0, description="initial correspondence threshold (metres)")
    min_motion_th: float = Field(0.1, ge=0.0, description="motion (metres) below which the threshold is not adapted")
    max_num_iterations: int = Field(500, ge=1)
    convergence_criterion: float = Field(1e-4, gt=0.0)
    max_num_threads: int = Field(0, ge=0, description="0: all cores")

    @model_validator(mode="after")
    def _ranges_ordered(self) -> "OdometryConfig":
        if self.min_range >= self.max_range:
            raise ValueError(f"min_range ({self.min_range}) must be below max_range ({self.max_range})")
        return self

    def to_kiss_config(self) -> KISSConfig:
        """The equivalent `kiss_icp.config.KISSConfig`."""
        config = KISSConfig()
        config.data.min_range = self.min_range
        config.data.max_range = self.max_range
        config.data.deskew = self.deskew
        config.mapping.voxel_size = self.voxel_size
        config.mapping.max_points_per_voxel = self.max_points_per_voxel
        config.adaptive_threshold.initial_threshold = self.initial_threshold
        config.adaptive_threshold.min_motion_th = self.min_motion_th
        config.registration.max_num_iterations = self.max_num_iterations
        config.registration.convergence_criterion = self.convergence_criterion
        config.registration.max_num_threads = self.max_num_threads
        return config


@dataclass(frozen=True)
class OdometryResult:
    """One registered scan.

    pose: (4,4) world <- sensor. points: (N,3) deskewed (when deskewing applied) and range-cropped scan
    in the sensor frame, full resolution, what MapMOS segments and fuses. kept: (N,) int64 index of each
    of those points in the input scan (for writing per-point labels of the full scan). map_points: (K,3)
    world-frame points for the local map, KISS-ICP's frame downsampled at half the map voxel (the points
    KISS-ICP adds to its own map). deskewed: whether motion compensation was applied.
    """

    pose: np.ndarray
    points: np.ndarray
    kept: np.ndarray
    map_points: np.ndarray
    deskewed: bool

    @property
    def position(self) -> np.ndarray:
        """(3,) sensor position in the world frame, metres."""
        return self.pose[:3, 3]

    def world_points(self) -> np.ndarray:
        """(N,3) `points` in the world frame."""
        return transform(self.points, self.pose)


def transform(points: np.ndarray, pose: np.ndarray) -> np.ndarray:
    """Apply a (4,4) rigid transform to (N,3) points."""
    return points @ pose[:3, :3].T + pose[:3, 3]


def map_downsample(frame: np.ndarray, voxel_size: float) -> np.ndarray:
    """(K,3) points of a range-cropped (N,3) scan that KISS-ICP (and the local map) take: one a voxel_size/2 cell."""
    return voxel_down_sample(frame, voxel_size * 0.5)


def timestamps_usable(timestamps: np.ndarray | None, n_points: int) -> bool:
    """Whether per-point timestamps can drive deskewing: one finite value a point, with some spread."""
    if timestamps is None or np.size(timestamps) == 0:
        return False
    if np.size(timestamps) != n_points:
        raise ValueError(f"got {np.size(timestamps)} timestamps for {n_points} points")
    if not np.isfinite(timestamps).all():
        return False
    return bool(np.ptp(timestamps) > 0)


class Odometry:
    """KISS-ICP registration of a stream of scans, one `register` call a scan.

    With deskewing on, KISS-ICP deskews from the third scan on (it needs a motion estimate) against a map
    that starts from skewed scans, so the trajectory carries an offset of about half a sweep's motion and
    the per-scan steps settle after a few scans (measured on a simulated 6.5 m/s drive: 0.3 m, 8 scans).
    """

    def __init__(self, config: OdometryConfig | None = None):
        self.config = config or OdometryConfig()
        self.kiss = KissICP(self.config.to_kiss_config())
        # Deskew only; range cropping happens here so that the kept indices are known.
        self._deskewer = Preprocessor(
            max_range=np.inf, min_range=-1.0, deskew=True, max_num_threads=self.config.max_num_threads
        )
        self._poses: list[np.ndarray] = []
        self._deviations: list[np.ndarray] = []  # what the adaptive threshold was given, to rebuild it

    def __getstate__(self) -> dict:
        """What a run checkpoint keeps (mapping.checkpoint): KISS-ICP's map points (per voxel, in insertion order),
        last pose and motion, and the threshold's inputs; `__setstate__` rebuilds the same registration state."""
        kiss = self.kiss
        return {
            "config": self.config,
            "poses": self._poses,
            "deviations": self._deviations,
            "last_pose": kiss.last_pose,
            "last_delta": kiss.last_delta,
            "map_points": kiss.local_map.point_cloud(),
        }

    def __setstate__(self, state: dict) -> None:
        self.__init__(state["config"])
        self._poses, self._deviations = state["poses"], state["deviations"]
        for deviation in self._deviations:
            self.kiss.adaptive_threshold.update_model_deviation(deviation)
        if len(state["map_points"]):
            self.kiss.local_map.add_points(state["map_points"])
        self.kiss.last_pose, self.kiss.last_delta = state["last_pose"], state["last_delta"]

    @property
    def poses(self) -> np.ndarray:
        """(K,4,4) world <- sensor pose of every scan registered so far."""
        return np.array(self._poses).reshape(-1, 4, 4)

    def write_kitti_poses(self, path: str | os.PathLike) -> None:
        """Write the poses so far as a KITTI pose file (sensor frame, no camera calibration applied)."""
        write_kitti_poses(path, self.poses)

    def write_tum_poses(self, path: str | os.PathLike, timestamps: np.ndarray | None = None) -> None:
        """Write the poses so far as a TUM trajectory; (K,) timestamps in seconds, default the scan index."""
        poses = self.poses
        write_tum_poses(path, poses, np.arange(len(poses), dtype=np.float64) if timestamps is None else timestamps)

    def register(
        self, points: np.ndarray, timestamps: np.ndarray | None = None, pose: np.ndarray | None = None
    ) -> OdometryResult:
        """Register one scan: (N,3) sensor-frame metres, optional (N,) per-point times in any unit.

        `pose` (4,4) world <- sensor replaces the ICP estimate (ground-truth poses): the scan is still
        cropped, deskewed with the motion between the given poses, downsampled and added to the map.
        """
        points = np.asarray(points, dtype=np.float64)
        if points.ndim != 2 or points.shape[1] != 3:
            raise ValueError(f"scan points must have shape (N, 3), got {points.shape}")
        if not np.isfinite(points).all():
            raise ValueError("scan points contain NaN or infinity")
        kiss = self.kiss
        deskew = self.config.deskew and timestamps_usable(timestamps, points.shape[0])
        if deskew:
            frame = self._deskewer.preprocess(points, np.asarray(timestamps, np.float64), kiss.last_delta)
            if frame.shape != points.shape:
                raise RuntimeError(f"KISS-ICP's deskewing returned {frame.shape[0]} of {points.shape[0]} points")
        else:
            frame = points
        kept = np.flatnonzero(within_range(frame, self.config.min_range, self.config.max_range))
        if kept.shape[0] == 0:
            raise ValueError(f"no point of the scan lies between {self.config.min_range} and {self.config.max_range} m")
        frame = np.ascontiguousarray(frame[kept])

        # KissICP.register_frame's steps (its voxelize), keeping the downsampled frame it adds to its map.
        frame_downsample = map_downsample(frame, self.config.voxel_size)
        source = voxel_down_sample(frame_downsample, self.config.voxel_size * 1.5)
        initial_guess = kiss.last_pose @ kiss.last_delta
        if pose is None:
            sigma = kiss.adaptive_threshold.get_threshold()
            new_pose = kiss.registration.align_points_to_map(
                points=source,
                voxel_map=kiss.local_map,
                initial_guess=initial_guess,
                max_correspondance_distance=3 * sigma,
                kernel=sigma,
            )
        else:
            new_pose = np.array(pose, dtype=np.float64)
            if new_pose.shape != (4, 4) or not np.isfinite(new_pose).all():
                raise ValueError(f"pose must be a finite (4, 4) matrix, got shape {new_pose.shape}")
            # Poses read from text (and composed) drift from orthogonal by ~1e-12, which KISS-ICP's Sophus
            # aborts the process on: the nearest rotation instead.
            u, _, vt = np.linalg.svd(new_pose[:3, :3])
            if np.linalg.det(u @ vt) < 0 or not np.allclose(u @ vt, new_pose[:3, :3], atol=1e-4):
                raise ValueError("pose's upper-left 3x3 block is not a rotation")
            new_pose[:3, :3] = u @ vt
        deviation = np.linalg.inv(initial_guess) @ new_pose
        kiss.adaptive_threshold.update_model_deviation(deviation)
        self._deviations.append(deviation)
        kiss.local_map.update(frame_downsample, new_pose)
        kiss.last_delta = np.linalg.inv(kiss.last_pose) @ new_pose
        kiss.last_pose = new_pose

        self._poses.append(new_pose)
        return OdometryResult(
            pose=new_pose.copy(),
            points=frame,
            kept=kept,
            map_points=transform(frame_downsample, new_pose),
            deskewed=deskew,
        )
