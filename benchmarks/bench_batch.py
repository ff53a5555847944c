"""`mosmap batch` throughput: drives/hour here with 1 and 2 drives at once, per-drive CPU and peak memory,
and the cluster scaling those measurements imply.

    python -m benchmarks.bench_batch [--drives 4] [--scans 12] [--sensor vlp32]      # from the repository root

Simulates --drives drives, then runs `mapping.batch.run_batch` (one task a drive, 1 CPU a drive, the default
pipeline config) into a fresh folder twice: on a local Ray of 1 core (one drive at a time), then of 2 cores
(two at once). The network has random weights with the default 50 m crop (its cost does not depend on its
weights) and a final bias of STATIC_BIAS, so that it calls every point static and the belief mesh gets
the points a trained network's would. Per run: wall time (Ray start and worker start-up included),
drives/hour and scans/s, the seconds spent outside drives (Ray and worker start-up; with 2 at once,
roughly); per drive the median wall and CPU seconds and the peak memory of its worker
process; the load average around each run, because this machine is shared. The cluster estimate: a node
of C cores and R GiB runs min(C, R / peak memory) drives at once, each taking its CPU seconds measured
here (a free core) or, as a pessimistic bound, its wall seconds one at a time here (cores as busy as
this machine's).
Prints a JSON object, then a table.
"""

import argparse
import json
import os
import statistics
import tempfile
import time
from pathlib import Path

import torch

from mapping.batch import name_drives, run_batch
from mapping.pipeline import PipelineConfig
from mapping.simulation import simulate
from mos.checkpoint import save_checkpoint
from mos.config import MOSConfig
from mos.network import MinkUNet14

NODES = ((16, 64.0), (64, 256.0))  # (cores, GiB) of the cluster nodes the estimate is made for
STATIC_BIAS = -20.0  # the random network calls every point static, as a trained one calls most


def measure(drives: list[Path], out: Path, config: PipelineConfig, cores: int) -> dict:
    """One batch on a local Ray of `cores` cores: throughput, per-drive medians, load before and after."""
    load_before = os.getloadavg()[0]
    start = time.perf_counter()
    rows = run_batch(name_drives(drives), out, config, local_cpus=cores, retries=0)
    wall = time.perf_counter() - start
    failed = [row["error"] for row in rows if row["status"] != "done"]
    if failed:
        raise SystemExit(f"bench_batch: a drive failed: {failed[0]}")
    scans = sum(row["scans"] for row in rows)
    return {
        "parallel_drives": cores,
        "wall_s": wall,
        "drives_per_hour": 3600 * len(rows) / wall,
        "scans_per_s": scans / wall,
        "outside_drives_s": wall - sum(row["wall_s"] for row in rows) / cores,  # Ray and worker start-up, roughly
        "drive_wall_s": statistics.median(row["wall_s"] for row in rows),
        "drive_cpu_s": statistics.median(row["cpu_s"] for row in rows),
        "drive_peak_memory_mb": max(row["peak_memory_mb"] for row in rows),
        "load_before": load_before,
        "load_after": os.getloadavg()[0],
    }


def cluster_estimate(alone: dict, scans_per_drive: int) -> list[dict]:
    """Drives/hour of a node running as many drives at once as its cores and memory allow, each drive taking
    its CPU seconds (a free core) or its wall seconds one at a time here (cores as busy as here)."""
    estimates = []
    for cores, gib in NODES:
        at_once = min(cores, int(gib * 1024 // alone["drive_peak_memory_mb"]))
        estimates.append(
            {
                "node_cores": cores,
                "node_gib": gib,
                "drives_at_once": at_once,
                "drives_per_hour_free_cores": 3600 * at_once / alone["drive_cpu_s"],
                "drives_per_hour_as_busy_as_here": 3600 * at_once / alone["drive_wall_s"],
                "scans_per_s_free_cores": at_once * scans_per_drive / alone["drive_cpu_s"],
            }
        )
    return estimates


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--drives", type=int, default=4)
    parser.add_argument("--scans", type=int, default=12, help="scans a drive")
    parser.add_argument("--sensor", default="vlp32")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory(prefix="bench-batch-") as tmp:
        tmp = Path(tmp)
        drives = [tmp / "drives" / f"drive-{seed}" for seed in range(args.drives)]
        for seed, root in enumerate(drives):
            simulate(root, args.sensor, args.scans, seed)
        torch.manual_seed(0)
        network = MinkUNet14()
        with torch.no_grad():
            network.final.bias.fill_(STATIC_BIAS)
        weights = save_checkpoint(tmp / "static.pt", network, MOSConfig(), {"source": "bench_batch"})
        config = PipelineConfig.model_validate({"mos": {"weights": weights}})
        runs = [measure(drives, tmp / f"out-{cores}", config, cores) for cores in (1, 2)]
    result = {
        "drives": args.drives,
        "scans_per_drive": args.scans,
        "sensor": args.sensor,
        "machine_cores": os.cpu_count(),
        "runs": runs,
        "speedup_2_over_1": runs[1]["drives_per_hour"] / runs[0]["drives_per_hour"],
        "cluster_estimate": cluster_estimate(runs[0], args.scans),
    }
    print(json.dumps(result, indent=2))
    print(f"\n{args.drives} {args.sensor} drives of {args.scans} scans, 1 CPU a drive, {os.cpu_count()} cores here")
    print(
        f"{'at once':>7} {'wall s':>8} {'outside s':>9} {'drives/h':>9} {'scans/s':>8} {'drive wall s':>13} "
        f"{'drive CPU s':>12} {'peak MB':>8} {'load':>11}"
    )
    for run in runs:
        print(
            f"{run['parallel_drives']:>7} {run['wall_s']:>8.1f} {run['outside_drives_s']:>9.1f} "
            f"{run['drives_per_hour']:>9.1f} "
            f"{run['scans_per_s']:>8.2f} {run['drive_wall_s']:>13.1f} {run['drive_cpu_s']:>12.1f} "
            f"{run['drive_peak_memory_mb']:>8.0f} {run['load_before']:>5.1f}-{run['load_after']:<5.1f}"
        )
    print(f"2 at once / 1 at once: {result['speedup_2_over_1']:.2f}x")
    for row in result["cluster_estimate"]:
        print(
            f"node of {row['node_cores']} cores, {row['node_gib']:.0f} GiB: {row['drives_at_once']} drives at once, "
            f"{row['drives_per_hour_free_cores']:.0f} drives/h on free cores "
            f"({row['drives_per_hour_as_busy_as_here']:.0f} as busy as here); N such nodes: N times that"
        )


if __name__ == "__main__":
    main()
