"""DUFOMap (PyPI `dufomap`, Duberg et al., RA-L 2024) on a folder of scans with given poses: wall time as JSON.

    python tools/dufomap_run.py VELODYNE_DIR POSES_KITTI [--resolution 0.1] [--d-s 0.2] [--d-p 2]
                                [--min-range 3] [--max-range 100] [--threads 0]

Runs in its own venv (numpy and dufomap only; benchmarks.bench_pipeline finds it through MOSMAP_DUFOMAP_VENV):
every scan (float32 x y z i .bin, sensor frame) cropped to min < |p| < max as mosmap crops it, integrated with
its pose (world <- sensor, KITTI rows), then the map propagated once and every scan segmented, so DUFOMap ends
with a label for every point, as `mosmap run` does. Prints {"seconds", "scans", "points", "dynamic_share"}.
"""

import argparse
import json
import time
from pathlib import Path

import numpy as np
from dufomap import dufomap


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("velodyne", type=Path)
    parser.add_argument("poses", type=Path)
    parser.add_argument("--resolution", type=float, default=0.1)
    parser.add_argument("--d-s", type=float, default=0.2)
    parser.add_argument("--d-p", type=int, default=2)
    parser.add_argument("--min-range", type=float, default=3.0)
    parser.add_argument("--max-range", type=float, default=100.0)
    parser.add_argument("--threads", type=int, default=0, help="0: every core")
    args = parser.parse_args()
    files = sorted(args.velodyne.glob("*.bin"))
    rows = np.loadtxt(args.poses, ndmin=2)
    if len(rows) != len(files):
        raise SystemExit(f"error: {args.poses}: {len(rows)} poses for {len(files)} scans in {args.velodyne}")
    poses = [np.vstack([row.reshape(3, 4), [0, 0, 0, 1]]) for row in rows]
    scans = []
    for path in files:
        points = np.fromfile(path, np.float32).reshape(-1, 4)[:, :3]
        distance = np.linalg.norm(points, axis=1)
        scans.append(np.ascontiguousarray(points[(distance > args.min_range) & (distance < args.max_range)]))
    start = time.perf_counter()
    mapper = dufomap(args.resolution, args.d_s, args.d_p, num_threads=args.threads)
    for points, pose in zip(scans, poses, strict=True):
        mapper.run(points, pose, cloud_transform=True)
    mapper.oncePropagateCluster(if_propagate=True, if_cluster=False)
    dynamic = sum(
        int(mapper.segment(points, pose, cloud_transform=True).sum()) for points, pose in zip(scans, poses, strict=True)
    )
    seconds = time.perf_counter() - start
    points = sum(len(p) for p in scans)
    print(json.dumps({"seconds": seconds, "scans": len(scans), "points": points, "dynamic_share": dynamic / points}))


if __name__ == "__main__":
    main()
