"""Render the README's realism picture: one simulated hdl64 scan next to one real KITTI scan, each as a
bird's-eye view (40 m around the sensor, coloured by height) and a range image (rings x azimuth, coloured
by range; empty pixels white), rings taken from the point order as `benchmarks/realism_statistics.py` does.

Usage: python -m tools.render_realism_figure SIM_ROOT REAL_VELODYNE_BIN docs/realism_hdl64.png
"""

import sys

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

from benchmarks.realism_statistics import rings_of  # noqa: E402
from mapping.io.semantic_kitti import SemanticKittiSequence  # noqa: E402
from mapping.simulation import SENSORS  # noqa: E402


def range_image(points: np.ndarray, beams: int, columns: int) -> np.ndarray:
    """(beams, columns) range in metres of each (ring, azimuth column) pixel, NaN where no point fell."""
    ring = rings_of(points[:, :3], beams)
    azimuth = np.arctan2(points[:, 1], points[:, 0])
    column = np.clip(((np.pi - azimuth) / (2 * np.pi) * columns).astype(np.int64), 0, columns - 1)
    image = np.full((ring.max() + 1, columns), np.nan)
    image[ring, column] = np.linalg.norm(points[:, :3], axis=1)
    return image


def main(sim_root: str, real_bin: str, out: str) -> None:
    sensor = SENSORS["hdl64"]
    beams, columns = len(sensor.elevations_deg), sensor.columns
    simulated = SemanticKittiSequence(sim_root).scan(0)
    real = np.fromfile(real_bin, dtype=np.float32).reshape(-1, 4)
    fig, axes = plt.subplots(2, 2, figsize=(14, 9), dpi=100, gridspec_kw={"height_ratios": [3, 1]})
    for column, (name, points) in enumerate(
        (("simulated hdl64 (mosmap simulate)", simulated), ("real KITTI HDL-64E", real))
    ):
        near = np.hypot(points[:, 0], points[:, 1]) < 40
        ax = axes[0, column]
        ax.scatter(
            points[near, 0],
            points[near, 1],
            s=0.05,
            c=np.clip(points[near, 2], -2.5, 2.0),
            cmap="viridis",
            rasterized=True,
        )
        ax.set_aspect("equal")
        ax.set_title(f"{name}: bird's-eye view, {len(points):,} points")
        ax.set_xlabel("x (m)")
        ax.set_ylabel("y (m)")
        image = range_image(points, beams, columns)
        axes[1, column].imshow(np.log(image), aspect="auto", cmap="turbo", interpolation="nearest")
        axes[1, column].set_title(f"range image (log range), {np.isnan(image).mean():.0%} empty")
        axes[1, column].set_xlabel("azimuth column")
        axes[1, column].set_ylabel("ring")
    fig.tight_layout()
    fig.savefig(out)
    print(f"wrote {out}")


if __name__ == "__main__":
    if len(sys.argv) != 4:
        sys.exit(__doc__)
    main(*sys.argv[1:])
