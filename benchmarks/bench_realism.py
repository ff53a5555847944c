"""Realism: statistics of simulated hdl64 and os1-128 drives against the real KITTI and Ouster scans.

    python -m benchmarks.bench_realism [--seeds 3] [--scans 30] [--data ../shared/data]

For each sensor it simulates `--seeds` drives of `--scans` scans, computes the statistics of
`realism_statistics.scan_statistics` on every `--sim-every`-th scan (and the moving share from the labels), and the
same on the matching real folders (every `--real-every`-th scan). A simulated value passes when it lies
inside the range of the real folders' medians or within 25 % of the nearest one; the moving share
passes when its median over scans is 1-5 %. Against a real folder that is not a street drive (the Ouster's
test capture) only the sensor's own statistics are judged; the scene-bound ones are shown, marked "scene".
Prints a JSON object, then a table.
"""

import argparse
import json
import tempfile
from pathlib import Path

import numpy as np

from benchmarks.realism_statistics import moving_statistics, scan_statistics
from mapping.simulation import SENSORS, simulate

REAL = {"hdl64": ("kitti_city_22", "kitti_odometry_00_first6", "kitti_traffic_78"), "os1-128": ("ouster_os1_128_3",)}
# Real folders that are not street drives (the Ouster's is an indoor/outdoor test capture, median range 11 m):
# against them only the sensor's own statistics compare; the rest depend on the scene and are marked "scene".
NOT_STREETS = {"ouster_os1_128_3"}
SENSOR_ROWS = {
    "ring_spacing_std_deg",
    "ring_elevation_spread_deg",
    "elevation_top_deg",
    "elevation_bottom_deg",
}
TOLERANCE = 0.25
MOVING_RANGE = (0.01, 0.05)
ROWS = {
    "points": ("points a scan", "{:,.0f}"),
    "moving_share": ("moving points a scan (median; target 1-5 %)", "{:.2%}"),
    "moving_share_p90": ("moving points a scan (90th percentile)", "{:.2%}"),
    "scans_without_moving": ("scans with no moving point", "{:.0%}"),
    "moving_within_8m": ("moving points within 8 m", "{:.0%}"),
    "ground_fraction": ("ground fraction (RANSAC plane, < 0.25 m)", "{:.1%}"),
    "ground_roughness_cm": ("ground roughness (std in 2 x 2 m cells), cm", "{:.2f}"),
    "isolated_share": ("isolated points (non-ground < 20 m, < 3 nbrs in 0.3 m)", "{:.3%}"),
    "clusters_40m": ("clusters within 40 m (0.25 m voxels, >= 20 pts)", "{:.0f}"),
    "small_clusters_40m": ("  of them smaller than 1 m", "{:.1f}"),
    "car_points_7_13m": ("points on a car-sized cluster at 7-13 m", "{:,.0f}"),
    "empty_pixels": ("empty range-image pixels", "{:.1%}"),
    "empty_run_length": ("mean run of empty pixels along a ring", "{:.2f}"),
    "empty_in_long_runs": ("empty pixels in runs of >= 5 along a ring", "{:.0%}"),
    "ego_returns": ("returns within 2 m (ego body)", "{:.3%}"),
    "ring_spacing_std_deg": ("ring spacing std, deg", "{:.3f}"),
    "ring_elevation_spread_deg": ("elevation spread within a ring, deg", "{:.3f}"),
    "elevation_top_deg": ("elevation top (99.9 %), deg", "{:+.1f}"),
    "elevation_bottom_deg": ("elevation bottom (0.1 %), deg", "{:+.1f}"),
    "road_intensity": ("intensity median on the ground", "{:.3f}"),
    "road_intensity_far_to_near": ("ground intensity 30-50 m / 5-15 m", "{:.2f}"),
    "bright_share": ("points with intensity > 0.8", "{:.2%}"),
}


def folder_statistics(velodyne: Path, labels: Path | None, beams: int, columns: int, every: int) -> list[dict]:
    """Statistics of every `every`-th scan of a KITTI-layout folder (with moving shares where labels exist)."""
    rng = np.random.default_rng(0)
    rows = []
    for path in sorted(velodyne.glob("*.bin"))[::every]:
        points = np.fromfile(path, dtype=np.float32).reshape(-1, 4)
        row = scan_statistics(points, beams, columns, rng)
        label_path = labels / (path.stem + ".label") if labels is not None else None
        if label_path is not None and label_path.is_file():
            row.update(moving_statistics(points, np.fromfile(label_path, dtype=np.uint32)))
        rows.append(row)
    return rows


def summarise(rows: list[dict]) -> dict[str, float]:
    """Median of each statistic over scans, plus the spread of the moving share."""
    names = {name for row in rows for name in row}
    out = {
        name: float(np.nanmedian([row.get(name, np.nan) for row in rows]))
        for name in names
        if any(np.isfinite(row.get(name, np.nan)) for row in rows)
    }
    shares = np.array([row["moving_share"] for row in rows if "moving_share" in row])
    if len(shares):
        out["moving_share_p90"] = float(np.percentile(shares, 90))
        out["scans_without_moving"] = float((shares == 0).mean())
    return out


def verdict(name: str, value: float, real: list[float], streets: bool = True) -> str:
    """'ok' where the simulated value is inside the real range or within 25 % of the nearest real value, else 'OUT';
    'scene' for a scene-bound statistic when no real folder is a street drive (`streets` False)."""
    if name == "moving_share":
        return "ok" if MOVING_RANGE[0] <= value <= MOVING_RANGE[1] else "OUT"
    real = [r for r in real if np.isfinite(r)]
    if not real or not np.isfinite(value) or name in ("moving_share_p90", "scans_without_moving", "moving_within_8m"):
        return ""
    if not streets and name not in SENSOR_ROWS:
        return "scene"
    if min(real) <= value <= max(real):
        return "ok"
    nearest = min(real, key=lambda r: abs(r - value))
    return "ok" if abs(value - nearest) <= TOLERANCE * abs(nearest) else "OUT"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=3)
    parser.add_argument("--scans", type=int, default=30, help="scans a simulated drive")
    parser.add_argument("--sim-every", type=int, default=3, help="use every n-th simulated scan")
    parser.add_argument("--data", type=Path, default=Path(__file__).resolve().parents[2] / "shared" / "data")
    parser.add_argument("--real-every", type=int, default=3, help="use every n-th real scan")
    parser.add_argument("--sensors", nargs="+", choices=list(REAL), default=list(REAL))
    args = parser.parse_args()
    for sensor in args.sensors:
        if not any((args.data / name / "velodyne").is_dir() for name in REAL[sensor]):
            parser.error(f"{args.data}: none of {', '.join(REAL[sensor])} found (pass --data)")
    result = {}
    with tempfile.TemporaryDirectory(prefix="bench-realism-") as tmp:
        for sensor in args.sensors:
            model = SENSORS[sensor]
            beams, columns = len(model.elevations_deg), model.columns
            sim_rows = []
            for seed in range(args.seeds):
                folder = simulate(Path(tmp) / f"{sensor}-{seed}", sensor, args.scans, seed)
                sim_rows += folder_statistics(folder / "velodyne", folder / "labels", beams, columns, args.sim_every)
            real = {}
            for name in REAL[sensor]:
                root = args.data / name
                if (root / "velodyne").is_dir():
                    labels = root / "labels" if (root / "labels").is_dir() else None
                    real[name] = summarise(
                        folder_statistics(
                            root / "velodyne",
                            labels,
                            beams,
                            columns,
                            args.real_every if name != "kitti_odometry_00_first6" else 1,
                        )
                    )
            result[sensor] = {"sim": summarise(sim_rows), "real": real, "seeds": args.seeds, "scans": args.scans}
    print(json.dumps(result, indent=2))
    for sensor, block in result.items():
        names = list(block["real"])
        streets = any(n not in NOT_STREETS for n in names)
        header = f"{'statistic':<58} {'sim ' + sensor:>14} {'':>5}" + "".join(f" {n[:22]:>22}" for n in names)
        print(f"\n{header}\n{'-' * len(header)}")
        for key, (label, fmt) in ROWS.items():
            if key not in block["sim"] and not any(key in r for r in block["real"].values()):
                continue
            value = block["sim"].get(key, np.nan)
            real_values = [block["real"][n].get(key, np.nan) for n in names]
            cells = "".join(f" {fmt.format(v) if np.isfinite(v) else '-':>22}" for v in real_values)
            shown = fmt.format(value) if np.isfinite(value) else "-"
            print(f"{label:<58} {shown:>14} {verdict(key, value, real_values, streets):>5}{cells}")


if __name__ == "__main__":
    main()
