"""Speed of the per-scan mapping core on real KITTI scans: odometry, local map, volumetric belief.

For every scan of MOSMAP_DATA/kitti_city_22 (HDL-64E, about 120k points) and of a simulated HDL-64E drive
(`mapping.simulation`, `--sim-scans` scans, longer than the 22 real ones, so the map reaches a typical size):
- odometry: `mapping.odometry.Odometry.register` against KISS-ICP's own loop (`KissICP.register_frame`,
  what `kiss_icp_pipeline` runs per scan) on the same scans in the same run, in lockstep;
- local map: `LocalMap.add` of the downsampled registered frame + `LocalMap.prune`, and reading the map
  back (`points_and_timestamps`, what the network needs every scan);
- belief: `VolumetricBelief.update` with all scan points plus a share of the map points (MapMOS fuses
  only the map points predicted moving; `--map-share` of them, default 10 %), then `query` of all scan
  points, then `prune`; once on an empty belief and once on one prefilled with `--prefill` voxels (a
  long drive's belief at 150 m holds far more voxels than 22 scans leave, and a big table is slower).
Each figure is the median over scans of each scan's fastest of `--passes` passes (other processes on a
shared machine only ever slow a pass down); Hz = 1 / median seconds. Prints a JSON object and a table.

    python -m benchmarks.bench_mapping_core       # from the repository root
"""

import argparse
import json
import tempfile
import time
from pathlib import Path

import numpy as np
from kiss_icp.kiss_icp import KissICP

from belief import VolumetricBelief
from mapping.io.semantic_kitti import read_scan
from mapping.local_map import LocalMap
from mapping.odometry import Odometry, OdometryConfig
from tools import parity

DEFAULT_DATA = parity.DATA / "kitti_city_22"


def load_scans(folder: Path) -> list[np.ndarray]:
    paths = sorted((folder / "velodyne").glob("*.bin"))
    if not paths:
        raise SystemExit(f"{folder}: no velodyne/*.bin scans found")
    return [read_scan(p)[:, :3].astype(np.float64) for p in paths]


def timed(fn, *args):
    start = time.perf_counter()
    out = fn(*args)
    return time.perf_counter() - start, out


def best_per_scan(seconds: list[list[float]]) -> np.ndarray:
    """(passes, scans) seconds -> (scans,) fastest pass of each scan (other processes only slow us down)."""
    return np.min(np.array(seconds), axis=0)


def bench_odometry(scans, config: OdometryConfig, passes: int) -> tuple[dict, list]:
    """Per-scan seconds of our wrapper and of KISS-ICP's own loop, run in lockstep on each scan (the order
    swapped every scan) so that load from other processes hits both alike."""
    ours, theirs = [], []
    for _ in range(passes):
        odometry, kiss = Odometry(config), KissICP(config.to_kiss_config())
        results, ours_pass, theirs_pass = [], [], []
        for index, scan in enumerate(scans):
            if index % 2:
                theirs_pass.append(timed(kiss.register_frame, scan, np.array([]))[0])
            seconds, result = timed(odometry.register, scan)
            ours_pass.append(seconds)
            results.append(result)
            if not index % 2:
                theirs_pass.append(timed(kiss.register_frame, scan, np.array([]))[0])
        ours.append(ours_pass)
        theirs.append(theirs_pass)
    ours, theirs = best_per_scan(ours), best_per_scan(theirs)
    return {
        "mosmap_odometry_ms": 1e3 * np.median(ours),
        "kiss_icp_register_frame_ms": 1e3 * np.median(theirs),
        "mosmap_odometry_hz": 1 / np.median(ours),
        "kiss_icp_register_frame_hz": 1 / np.median(theirs),
        "odometry_time_ratio_ours_over_kiss": np.median(ours / theirs),
    }, results


def bench_local_map(results, config: OdometryConfig, passes: int) -> tuple[dict, list[tuple[np.ndarray, np.ndarray]]]:
    add_prune, read = [], []
    for _ in range(passes):
        local_map = LocalMap.from_config(config)
        maps, add_prune_pass, read_pass = [], [], []
        for index, result in enumerate(results):
            seconds_read, map_state = timed(local_map.points_and_timestamps)
            maps.append(map_state)
            start = time.perf_counter()
            local_map.add(result.map_points, index)
            local_map.prune(result.position)
            add_prune_pass.append(time.perf_counter() - start)
            read_pass.append(seconds_read)
        add_prune.append(add_prune_pass)
        read.append(read_pass)
    add_prune, read = best_per_scan(add_prune), best_per_scan(read)
    return {
        "local_map_add_prune_ms": 1e3 * np.median(add_prune),
        "local_map_add_prune_hz": 1 / np.median(add_prune),
        "local_map_read_ms": 1e3 * np.median(read),
        "local_map_points_after_all_scans": len(local_map),
        "local_map_voxels_after_all_scans": local_map.n_voxels,
        "map_points_added_per_scan_median": int(np.median([r.map_points.shape[0] for r in results])),
    }, maps


def prefilled_belief(n_voxels: int, rng: np.random.Generator) -> VolumetricBelief:
    """A belief already holding `n_voxels` voxels within 140 m, 20-40 m above the street (stand-in for a
    long drive's history; they never coincide with the scans' voxels)."""
    belief = VolumetricBelief(voxel_size=0.25, max_range=150.0)
    radius, angle = 140.0 * np.sqrt(rng.random(n_voxels)), rng.uniform(0, 2 * np.pi, n_voxels)
    points = np.stack([radius * np.cos(angle), radius * np.sin(angle), rng.uniform(20.0, 40.0, n_voxels)], 1)
    belief.update(points, rng.normal(size=n_voxels))
    return belief


def bench_belief(results, maps, map_share: float, passes: int, prefill: int = 0) -> dict:
    """All scan points plus `map_share` of the map points fused, all scan points queried, then pruned;
    the same inputs every pass."""
    update_query, prune = [], []
    for _ in range(passes):
        rng = np.random.default_rng(0)
        belief = prefilled_belief(prefill, rng)
        update_query_pass, prune_pass, fused, growth = [], [], [], []
        for result, (map_points, _) in zip(results, maps, strict=True):
            before = len(belief)
            scan_world = result.world_points()
            moving_map = map_points[rng.random(map_points.shape[0]) < map_share]
            points = np.concatenate([scan_world, moving_map])
            logits = rng.normal(-2.0, 3.0, points.shape[0])
            start = time.perf_counter()
            belief.update(points, logits)
            belief.query(scan_world)
            update_query_pass.append(time.perf_counter() - start)
            prune_pass.append(timed(belief.prune, result.position)[0])
            fused.append(points.shape[0])
            growth.append(len(belief) - before)
        update_query.append(update_query_pass)
        prune.append(prune_pass)
    update_query, prune = best_per_scan(update_query), best_per_scan(prune)
    return {
        "belief_points_fused_per_scan_median": int(np.median(fused)),
        "belief_update_query_ms": 1e3 * np.median(update_query),
        "belief_update_query_hz": 1 / np.median(update_query),
        "belief_prune_ms": 1e3 * np.median(prune),
        "belief_update_query_prune_hz": 1 / np.median(update_query + prune),
        "belief_voxels_after_all_scans": len(belief),
        "belief_new_voxels_per_scan_median": int(np.median(growth[1:])),
        "belief_megabytes_after_all_scans": belief.nbytes / 2**20,
    }


def warm_up_jit(scan: np.ndarray) -> None:
    """Load (or compile, the first time) the numba kernels so the first scan is not timed with them."""
    belief, local_map = VolumetricBelief(), LocalMap.from_config(OdometryConfig())
    belief.update(scan[:100], np.zeros(100))
    belief.query(scan[:100])
    belief.prune(np.zeros(3))
    local_map.add(scan[:100], 0)
    local_map.points_and_timestamps()
    local_map.prune(np.zeros(3))


def simulated_hdl64(n_scans: int, folder: Path) -> Path:
    """A simulated HDL-64E street drive (mapping.simulation) written under `folder`."""
    from mapping.simulation.drive import simulate

    return simulate(folder, "hdl64", scans=n_scans, seed=0)


def bench_drive(scans: list[np.ndarray], args: argparse.Namespace) -> dict:
    """Every figure for one drive."""
    config = OdometryConfig()
    report = {"scans": len(scans), "points_per_scan_median": int(np.median([len(s) for s in scans]))}
    odometry_report, results = bench_odometry(scans, config, args.passes)
    local_map_report, maps = bench_local_map(results, config, args.passes)
    report |= odometry_report | local_map_report
    report |= bench_belief(results, maps, args.map_share, args.passes)
    if args.prefill:
        prefilled = bench_belief(results, maps, args.map_share, args.passes, args.prefill)
        kept = ("update_query_ms", "update_query_hz", "prune_ms", "update_query_prune_hz", "voxels_after", "megabytes")
        report |= {f"prefilled_{k}": v for k, v in prefilled.items() if any(word in k for word in kept)}
    return {k: (round(float(v), 3) if isinstance(v, (float, np.floating)) else v) for k, v in report.items()}


def print_table(reports: dict[str, dict]) -> None:
    names = list(reports)
    keys = list(dict.fromkeys(k for r in reports.values() for k in r))
    width = max(map(len, keys))
    print(f"\n{'':<{width}}  " + "  ".join(f"{n:>16}" for n in names))
    for k in keys:
        print(f"{k:<{width}}  " + "  ".join(f"{str(reports[n].get(k, '')):>16}" for n in names))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", type=Path, default=DEFAULT_DATA, help="folder with velodyne/*.bin")
    parser.add_argument(
        "--sim-scans", type=int, default=60, help="also run on a simulated HDL-64E drive of this many scans (0: skip)"
    )
    parser.add_argument("--passes", type=int, default=3, help="passes over the scans; each scan's fastest pass counts")
    parser.add_argument("--map-share", type=float, default=0.10, help="share of map points fused (predicted moving)")
    parser.add_argument(
        "--prefill", type=int, default=2_000_000, help="also time a belief prefilled with this many voxels (0: skip)"
    )
    parser.add_argument("--json-out", type=Path, help="also write the JSON here")
    args = parser.parse_args()

    drives = {args.data.name: load_scans(args.data)}
    with tempfile.TemporaryDirectory() as tmp:
        if args.sim_scans:
            drives["sim_hdl64"] = load_scans(simulated_hdl64(args.sim_scans, Path(tmp)))
    warm_up_jit(drives[args.data.name][0])
    reports = {name: bench_drive(scans, args) for name, scans in drives.items()}

    text = json.dumps(reports, indent=2)
    print(text)
    if args.json_out:
        args.json_out.write_text(text + "\n")
    print_table(reports)


if __name__ == "__main__":
    main()
