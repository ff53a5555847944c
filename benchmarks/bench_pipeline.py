"""End-to-end `mosmap run` speed and memory: per-stage Hz on KITTI-size drives, with and without baselines.

    python -m benchmarks.bench_pipeline [--weights FILE] [--sim-scans 60] [--threads N] [--workers W ...]
                                        [--no-baselines] [--long 0] [--long-drive DIR] [--memory-only]
                                        [--curve PNG] [--untiled N]
                                        [--baseline CHECKOUT] [--dufomap-python PYTHON]

Drives: the real ../shared/data/kitti_traffic_78 (HDL-64E, 78 scans; MOSMAP_DATA) and a simulated hdl64
drive of --sim-scans scans, each with the default config, without and with --baselines (same process,
one after the other), once for each --workers count (scans predicted at once; default 1 and 2, so the
same run measures the overlap against one at a time). The mos and baseline stages are their worker
threads' time, which overlaps the other stages: total Hz is the wall clock's. --long N also runs an
N-scan simulated drive without baselines (default config: tiles leave memory for OUT/.tiles, a checkpoint
every 300 scans) and samples the process's resident memory every 50 scans; `--long-drive DIR` keeps that
drive in DIR (simulated there in a child process when DIR holds none, so the simulator's memory is not
counted) for reruns; --memory-only runs just that drive (memory needs no quiet machine, speed does) and
prints each sample to stderr as it is taken; `--curve PNG` draws the samples (resident MB against scans).
`--untiled N` times kitti_traffic_78 N times with the default config and N times with every store in memory
and no checkpoint (UNTILED), alternating, and prints the medians and their ratio (with --memory-only: only that).
`--baseline CHECKOUT` also runs another checkout's `mosmap run` (its .venv, default config, no baselines) on
each speed drive, and `--dufomap-python` DUFOMap (tools/dufomap_run.py in a venv with `pip install dufomap`;
default $MOSMAP_DUFOMAP_VENV/bin/python, ../dufomap-venv beside the checkout) on the same scans with the poses
our run wrote, resolution 0.1, d_s 0.2, d_p 2, all cores: wall seconds and the ratio to ours, same run.
Prints a table and a JSON document.
"""

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np
import torch

from mapping.datasets import open_drive
from mapping.pipeline import PipelineConfig, RunProgress, StaticMapPipeline, load_predictor, prepare_output
from mapping.simulation import simulate
from tools.parity import DATA, ROOT, checkout_python

DUFOMAP_PYTHON = Path(os.environ.get("MOSMAP_DUFOMAP_VENV", ROOT.parent / "dufomap-venv")) / "bin" / "python"

STAGES = ("read", "odometry", "local map", "mos", "belief", "tsdf", "baseline", "write", "checkpoint", "total")


UNTILED = {"tile_size": 100_000.0, "checkpoint_every": None}  # every store in memory, no checkpoint


def run(
    drive_path: Path, out: Path, predictor, baselines: bool, workers: int, memory_every: int = 0, **outputs
) -> dict:
    config = PipelineConfig.model_validate(
        {"mos": {"workers": workers}, "outputs": {"baselines": baselines, "report": False, **outputs}}
    )
    prepare_output(out, config, overwrite=True)
    samples = []

    def progress(p: RunProgress) -> None:
        if memory_every and p.done % memory_every == 0:
            samples.append((p.done, p.memory_mb))
            print(
                f"{p.done}/{p.total} scans, {p.hz:.2f} Hz, resident {p.memory_mb:.0f} MB, "
                f"{p.tiles_on_disk} tiles on disk",
                file=sys.stderr,
                flush=True,
            )

    metrics = StaticMapPipeline(open_drive(drive_path), out, config, predictor).run(progress)
    return {
        "scans": metrics["scans"],
        "timings": metrics["timings"],
        "peak_mb": metrics["peak_memory_mb"],
        "memory_mb": samples,
    }


def untiled_comparison(drive: Path, out: Path, predictor, workers: int, repeats: int) -> None:
    """Total seconds of the default config (tiles, checkpoints) and of UNTILED, alternating, `repeats` each:
    medians and their ratio, printed."""
    import statistics

    seconds = {"tiled": [], "untiled": []}
    for _ in range(repeats):
        for name, outputs in (("tiled", {}), ("untiled", UNTILED)):
            seconds[name].append(run(drive, out, predictor, False, workers, **outputs)["timings"]["total"]["seconds"])
    tiled, untiled = (statistics.median(seconds[name]) for name in ("tiled", "untiled"))
    print(f"kitti_traffic_78 tiled {seconds['tiled']} untiled {seconds['untiled']} s", file=sys.stderr)
    print(f"kitti_traffic_78: tiled {tiled:.2f} s, untiled {untiled:.2f} s (medians), ratio {tiled / untiled:.3f}")


def long_simulated_drive(folder: Path, scans: int) -> Path:
    """The long hdl64 drive (seed 4) in `folder`, simulated in a child process when it holds no such drive."""
    if len(list(folder.glob("sequences/00/velodyne/*.bin"))) != scans:
        code = f"from mapping.simulation import simulate; simulate({str(folder)!r}, 'hdl64', {scans}, seed=4)"
        subprocess.run([sys.executable, "-c", code], check=True)
    return folder


def memory_curve(path: Path, series: dict[str, list[tuple[int, float]]]) -> None:
    """Resident memory (GB) against scans done, a line for each labelled list of (scans, MB) samples, as a PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    figure, ax = plt.subplots(figsize=(7, 3.5))
    for label, samples in series.items():
        scans, mb = np.array(samples).T
        ax.plot(scans, mb / 1024, marker=".", label=label)
    ax.set(xlabel="scans", ylabel="resident memory (GB)", ylim=(0, None), title="mosmap run, default config")
    ax.grid(alpha=0.3)
    ax.legend()
    figure.tight_layout()
    figure.savefig(path, dpi=110)
    plt.close(figure)


def run_baseline(checkout: Path, drive_path: Path, out: Path, workers: int) -> dict:
    """Another checkout's `mosmap run` (its own .venv) on the drive, default config: its pipeline seconds (the same
    clock as ours: the scans, not the process start or the meshes after them) and timings."""
    command = [
        str(checkout_python(checkout)),
        "-m",
        "mapping.cli",
        "run",
        str(drive_path),
        "--out",
        str(out),
        "--overwrite",
    ]
    subprocess.run([*command, "--workers", str(workers)], cwd=checkout, check=True, capture_output=True)
    metrics = json.loads((out / "metrics.json").read_text())
    return {
        "seconds": metrics["timings"]["total"]["seconds"],
        "timings": metrics["timings"],
        "peak_mb": metrics["peak_memory_mb"],
    }


def run_dufomap(python: Path, drive_path: Path, poses: Path) -> dict:
    """tools/dufomap_run.py in DUFOMap's venv on the drive's scans with our poses."""
    velodyne = next(p for p in (drive_path / "velodyne", drive_path) if p.is_dir() and any(p.glob("*.bin")))
    command = [str(python), str(ROOT / "tools" / "dufomap_run.py"), str(velodyne), str(poses)]
    return json.loads(subprocess.run(command, check=True, capture_output=True, text=True).stdout.splitlines()[-1])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--weights", type=Path, default=None)
    parser.add_argument("--sim-scans", type=int, default=60)
    parser.add_argument("--long", type=int, default=0, help="scans of the memory drive (0: skip)")
    parser.add_argument("--threads", type=int, default=None, help="the network's torch threads (default: the config's)")
    parser.add_argument("--workers", type=int, nargs="+", default=[1, 2], help="scans predicted at once")
    parser.add_argument("--no-baselines", action="store_true", help="skip the runs with --baselines")
    parser.add_argument("--long-drive", type=Path, help="folder of the long drive (simulated there if missing)")
    parser.add_argument(
        "--memory-only", action="store_true", help="skip the speed drives (with --long or --untiled: just those)"
    )
    parser.add_argument("--curve", type=Path, help="PNG of the long drive's resident memory against scans")
    parser.add_argument(
        "--untiled", type=int, default=0, help="also time kitti_traffic_78 N times each, tiled (default) and untiled"
    )
    parser.add_argument("--baseline", type=Path, help="another checkout (with its own .venv) run on the same drives")
    parser.add_argument("--dufomap-python", type=Path, default=DUFOMAP_PYTHON, help="a venv's python with dufomap")
    args = parser.parse_args()
    if args.memory_only and not (args.long or args.untiled):
        parser.error("--memory-only needs --long N or --untiled N")
    mos = {"weights": args.weights, **({"threads": args.threads} if args.threads else {})}
    predictor = load_predictor(PipelineConfig.model_validate({"mos": mos}).mos)
    results = {}
    with tempfile.TemporaryDirectory() as work:
        work = Path(work)
        drives = {}
        if not args.memory_only:
            drives["kitti_traffic_78"] = DATA / "kitti_traffic_78"
            drives["sim hdl64"] = simulate(work / "sim", "hdl64", args.sim_scans, seed=3)
        for name, path in drives.items():
            for baselines in (False,) if args.no_baselines else (False, True):
                for workers in args.workers:
                    key = f"{name}{' + baselines' if baselines else ''}, {workers} at once"
                    results[key] = run(path, work / "out", predictor, baselines, workers)
                    if baselines or workers != max(args.workers):
                        continue
                    if args.baseline:
                        results[key]["baseline"] = run_baseline(args.baseline, path, work / "base_out", workers)
                    if args.dufomap_python.is_file():
                        results[key]["dufomap"] = run_dufomap(
                            args.dufomap_python, path, work / "out" / "poses_kitti.txt"
                        )
        if args.untiled:
            untiled_comparison(DATA / "kitti_traffic_78", work / "out", predictor, max(args.workers), args.untiled)
        if args.long:
            long_drive = long_simulated_drive(args.long_drive or work / "long", args.long)
            workers = max(args.workers)
            key = f"sim hdl64 {args.long} scans, {workers} at once"
            results[key] = run(long_drive, work / "out", predictor, False, workers, memory_every=50)
            if args.curve:
                memory_curve(args.curve, {key: results[key]["memory_mb"]})
    print(json.dumps({"threads": torch.get_num_threads(), "drives": results}, indent=1))
    print("\n| drive | scans | " + " | ".join(f"{s} Hz" for s in STAGES) + " | peak MB |")
    print("|---|---|" + "---|" * (len(STAGES) + 1))
    for key, r in results.items():
        hz = [f"{r['timings'][s]['hz']:.2f}" if s in r["timings"] else "-" for s in STAGES]
        print(f"| {key} | {r['scans']} | " + " | ".join(hz) + f" | {r['peak_mb']:.0f} |")
    for key, r in results.items():
        ours = r["timings"]["total"]["seconds"]
        for name, other in (("baseline", r.get("baseline")), ("DUFOMap", r.get("dufomap"))):
            if other:
                seconds = other["seconds"]
                print(f"{key}: {name} {seconds:.1f} s, ours {ours:.1f} s ({seconds / ours:.2f}x ours)")
    for key, r in results.items():
        if r["memory_mb"]:
            print(f"{key}: resident MB every 50 scans: " + ", ".join(f"{mb:.0f}" for _, mb in r["memory_mb"]))
            scans, mb = np.array(r["memory_mb"]).T
            tail = mb[scans >= scans[-1] - 2000]
            span = min(2000, scans[-1] - scans[0])
            print(
                f"{key}: peak {r['peak_mb']:.0f} MB; the last {span:.0f} scans add {tail[-1] - tail[0]:.0f} MB "
                f"(largest sample there {tail.max():.0f} MB)"
            )


if __name__ == "__main__":
    main()
