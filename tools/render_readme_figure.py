"""Render the README's picture: a bird's-eye view of a simulated drive, moving points in red.

Needs matplotlib (not a mosmap dependency): `pip install matplotlib`.
Usage (from the repository root): python -m tools.render_readme_figure SEMANTIC_KITTI_ROOT docs/simulated_drive.png
"""

import sys

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
from scipy.spatial import cKDTree

from mapping.io.semantic_kitti import SemanticKittiSequence, is_moving, semantic_class

PARKED_CLASSES = (10, 11, 18, 20, 30, 31)


def main(root: str, out: str) -> None:
    sequence = SemanticKittiSequence(root)
    poses = sequence.poses
    world, moving, parked = [], [], []
    for index in range(0, len(sequence), max(1, len(sequence) // 10)):
        scan, labels = sequence.scan(index), sequence.labels(index)
        world.append(scan[:, :3] @ poses[index][:3, :3].T + poses[index][:3, 3])
        moving.append(is_moving(labels))
        parked.append(np.isin(semantic_class(labels), PARKED_CLASSES))
    points, moving, parked = np.concatenate(world), np.concatenate(moving), np.concatenate(parked)
    sensor_height = poses[cKDTree(poses[:, :2, 3]).query(points[:, :2])[1], 2, 3]
    above_ground = points[:, 2] > sensor_height - 1.4
    near = np.linalg.norm(points[:, :2] - poses[:, :2, 3].mean(axis=0), axis=1) < 60.0
    keep = near & (above_ground | moving)
    moving, parked = moving & near, parked & near
    fig, ax = plt.subplots(figsize=(9, 6), dpi=110)
    static = keep & ~moving & ~parked
    ax.scatter(points[static, 0], points[static, 1], s=0.05, c=points[static, 2], cmap="Greys_r", rasterized=True)
    ax.scatter(points[parked, 0], points[parked, 1], s=0.3, c="tab:blue", label="agents at rest (static classes)")
    ax.scatter(points[moving, 0], points[moving, 1], s=0.3, c="tab:red", label="moving agents (251-259)")
    ax.plot(poses[:, 0, 3], poses[:, 1, 3], c="tab:green", lw=2, label="sensor trajectory")
    ax.set_aspect("equal")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.legend(loc="upper right", markerscale=15, fontsize=8)
    ax.set_title("mosmap simulate --sensor hdl64: every 10th scan of a labelled synthetic drive")
    fig.tight_layout()
    fig.savefig(out)


if __name__ == "__main__":
    main(*sys.argv[1:3])
