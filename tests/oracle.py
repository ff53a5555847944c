"""A test double for the MOS network: a simulated drive's true labels as logits (never a model of the network).

Scan points are matched to their own scan's labelled points; map points (sensor frame of the current
scan) are moved into the world with the current scan's ground-truth pose and matched to the labelled
points of the scan they came from. Moving gets +LOGIT, static -LOGIT, points outside the crop 0.
`mosmap_run` runs the CLI with it in place of the network.
"""

import numpy as np
import pytest
from scipy.spatial import cKDTree
from typer.testing import CliRunner

from mapping.io.semantic_kitti import SemanticKittiSequence, is_moving
from mapping.odometry import transform
from mos.config import MOSConfig
from mosmap_common import within_range

LOGIT = 8.0


class OraclePredictor:
    def __init__(self, folder, config: MOSConfig | None = None):
        self.sequence = SemanticKittiSequence(folder)
        self.config = config or MOSConfig()
        self.poses = np.linalg.inv(self.sequence.poses[0]) @ self.sequence.poses
        self._trees: dict[int, tuple[cKDTree, np.ndarray, cKDTree]] = {}
        self.calls = 0

    def _scan(self, index: int):
        if index not in self._trees:
            points = self.sequence.scan(index)[:, :3].astype(np.float64)
            moving = is_moving(self.sequence.labels(index))
            world = transform(points, self.poses[index])
            self._trees[index] = (cKDTree(points), moving, cKDTree(world))
        return self._trees[index]

    def _logits(self, moving: np.ndarray, points: np.ndarray) -> np.ndarray:
        logits = np.where(moving, LOGIT, -LOGIT).astype(np.float32)
        logits[~within_range(points, self.config.min_range, self.config.max_range)] = 0.0
        return logits

    def predict(self, scan_points, map_points, map_timestamps, scan_index=None):
        self.calls += 1
        scan_points = np.asarray(scan_points, np.float64)
        map_points = np.asarray(map_points, np.float64)
        sensor_tree, moving, _ = self._scan(int(scan_index))
        scan_moving = moving[sensor_tree.query(scan_points)[1]] if len(scan_points) else np.zeros(0, bool)
        map_moving = np.zeros(len(map_points), bool)
        world = transform(map_points, self.poses[int(scan_index)])
        for stamp in np.unique(map_timestamps).astype(int):
            rows = np.flatnonzero(map_timestamps == stamp)
            _, source_moving, world_tree = self._scan(stamp)
            map_moving[rows] = source_moving[world_tree.query(world[rows])[1]]
        return self._logits(scan_moving, scan_points), self._logits(map_moving, map_points)


# `mosmap run` with the oracle: quick settings (labels do not depend on either), label folders it compares.
QUICK = ["--set", "outputs.report=false", "--set", "tsdf.voxel_size=0.2"]
LABEL_FOLDERS = ("belief", "scan", "map")


def mosmap_run(data, out, oracle_drive, *options: str):
    """`mosmap run DATA --out OUT OPTIONS` with the oracle for the network; asserts it succeeded."""
    with pytest.MonkeyPatch.context() as patch:
        patch.setattr("mapping.pipeline.load_predictor", lambda section: OraclePredictor(oracle_drive))
        from mapping.cli import app

        result = CliRunner().invoke(app, ["run", str(data), "--out", str(out), *QUICK, *options])
    assert result.exit_code == 0, result.output
    return result


def assert_same_labels(out, reference, scans: int) -> None:
    """Every label file of `scans` scans in OUT/labels/{belief,scan,map} equals the reference run's, byte for byte."""
    for folder in LABEL_FOLDERS:
        ours = sorted((out / "labels" / folder).glob("*.label"))
        assert [p.name for p in ours] == [f"{i:06d}.label" for i in range(scans)]
        for path in ours:
            assert path.read_bytes() == (reference / "labels" / folder / path.name).read_bytes(), (folder, path.name)
