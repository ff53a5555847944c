"""Simulation speed: seconds and points per scan for every sensor, and the 100-scan hdl64 drive.

    python -m benchmarks.bench_simulate [--scans 20] [--drive-scans 100] [--sensors hdl64 ...] [--layouts grid ...]

Per sensor it simulates a short drive and reports the median time between consecutive scans written
(ray casting, labels, noise, writing) and the median points per scan; then it times a whole
`simulate(out, "hdl64", 100, seed)` call (scene generation included) in each street layout against the
60 s target, in wall and in CPU seconds (the process's own: on a machine shared with other jobs, what a
quiet core would take). Prints a JSON object, then a table.
"""

import argparse
import json
import tempfile
import time
from pathlib import Path

import numpy as np

from mapping.simulation import SENSORS, simulate
from mapping.simulation.layouts import LAYOUTS

DRIVE_TARGET_S = 60.0
# points per scan of the real sensors in a street scene (issue 2)
REAL_POINTS = {
    "hdl64": (80_000, 140_000),
    "vlp32": (15_000, 70_000),
    "os1-128": (60_000, 140_000),
    "livox-mid40": (3_000, 30_000),
    "livox-avia": (10_000, 60_000),
}


def sensor_figures(out: Path, sensor: str, scans: int, seed: int) -> dict:
    marks = []
    start = time.perf_counter()
    simulate(out, sensor, scans, seed, progress=lambda done, total: marks.append(time.perf_counter()))
    total = time.perf_counter() - start
    points = [(p.stat().st_size // 16) for p in sorted((out / "sequences" / "00" / "velodyne").glob("*.bin"))]
    return {
        "seconds_per_scan": float(np.median(np.diff(marks))),
        "points_per_scan": int(np.median(points)),
        "points_min": int(min(points)),
        "points_max": int(max(points)),
        "setup_seconds": float(marks[0] - start),
        "total_seconds": total,
        "scans": scans,
        "real_range": list(REAL_POINTS[sensor]),
        "in_real_range": bool(REAL_POINTS[sensor][0] <= np.median(points) <= REAL_POINTS[sensor][1]),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scans", type=int, default=20, help="scans a sensor for the per-scan figures")
    parser.add_argument("--drive-scans", type=int, default=100, help="scans of the timed hdl64 drive")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--sensors", nargs="*", default=list(SENSORS), help="sensors of the per-scan figures")
    parser.add_argument("--layouts", nargs="+", default=list(LAYOUTS), help="layouts of the timed hdl64 drive")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory(prefix="bench-simulate-") as tmp:
        sensors = {name: sensor_figures(Path(tmp) / name, name, args.scans, args.seed) for name in args.sensors}
        drives = {}
        for layout in args.layouts:
            start, cpu = time.perf_counter(), time.process_time()
            simulate(Path(tmp) / layout, "hdl64", args.drive_scans, args.seed, layout=layout)
            seconds, cpu_seconds = time.perf_counter() - start, time.process_time() - cpu
            ratio = seconds / DRIVE_TARGET_S
            drives[layout] = {"seconds": seconds, "cpu_seconds": cpu_seconds, "ratio_to_target": ratio}
    result = {
        "sensors": sensors,
        "hdl64_drive": {"scans": args.drive_scans, "target_seconds": DRIVE_TARGET_S, "layouts": drives},
    }
    print(json.dumps(result, indent=2))
    print(f"\n{'sensor':<12} {'s/scan':>8} {'points/scan':>12} {'min':>8} {'max':>8} {'real range':>16} {'setup s':>8}")
    for name, row in sensors.items():
        real = f"{row['real_range'][0] // 1000}k-{row['real_range'][1] // 1000}k"
        print(
            f"{name:<12} {row['seconds_per_scan']:>8.3f} {row['points_per_scan']:>12,} {row['points_min']:>8,} "
            f"{row['points_max']:>8,} {real:>16} {row['setup_seconds']:>8.2f}"
        )
    for layout, row in drives.items():
        print(
            f"hdl64 drive of {args.drive_scans} scans, {layout}: {row['seconds']:.1f} s wall, "
            f"{row['cpu_seconds']:.1f} s CPU (target < {DRIVE_TARGET_S:.0f} s, ratio {row['ratio_to_target']:.2f})"
        )


if __name__ == "__main__":
    main()
