"""The MOS model on the real scans in MOSMAP_DATA (default ../shared/data): the training issue's real-scan checks.

    python -m tools.real_scan_checks [--weights FILE] [--out docs/real_scans]
    python -m tools.real_scan_checks --labelled-only --weights A.pt B.pt ...   (40 s for one, 75 s for five here)

Runs `mosmap run` (KISS-ICP, local map, network, belief; no baselines) on each real folder, then reports
- kitti_odometry_00_first6, frames 1-2 (real SemanticKITTI labels, one moving motorcyclist): the share
  of static points predicted moving and the motorcyclist's recall, for the scan and the belief labels;
  the same for frames 2-0 of the six scans played backwards (`reversed_drive`), whose maps hold 3-5
  scans (frames 1-2 forwards hold 1-2: a drive's start);
- kitti_city_22 and kitti_traffic_78 (real, unlabelled): the share of points predicted moving per scan,
  plotted along each drive, bird's-eye renders (moving in red) of a few scans, and a motion-consistency
  proxy for precision and recall (`motion_consistency`).
Prints a table and writes OUT/real_scans.json and the PNGs.
"""

import argparse
import tempfile
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from mapping.datasets import open_drive
from mapping.io.poses import read_kitti_poses
from mapping.io.semantic_kitti import moving_targets, read_labels, read_scan
from mapping.pipeline import MOVING_LABEL, PipelineConfig, StaticMapPipeline, prepare_output
from mos.metrics import IoUCounts
from mosmap_common import atomic_path, write_json_atomic
from tools.parity import DATA

LABELLED = "kitti_odometry_00_first6"
REVERSED = f"{LABELLED}_reversed"
UNLABELLED = ("kitti_city_22", "kitti_traffic_78")


def run_folder(folder: Path, work: Path, weights: Path | None) -> Path:
    config = PipelineConfig.model_validate({"mos": {"weights": weights}, "outputs": {"report": False}})
    out = prepare_output(work / folder.name, config)
    StaticMapPipeline(open_drive(folder), out, config).run()
    return out


def labelled_check(folder: Path, run: Path) -> dict:
    """Static points marked moving and moving recall on the labelled frames but the drive's first (empty map)."""
    first = min(p.stem for p in (folder / "velodyne").glob("*.bin"))
    frames = sorted(p.stem for p in (folder / "labels").glob("*.label") if p.stem != first)
    result = {}
    for kind in ("scan", "belief"):
        counts = IoUCounts()
        for frame in frames:
            truth = moving_targets(read_labels(folder / "labels" / f"{frame}.label"))
            counts.add(read_labels(run / "labels" / kind / f"{frame}.label") == MOVING_LABEL, truth)
        result[kind] = counts.as_dict()
    return result


def labelled_checks(weights: Path | None, work: Path) -> dict:
    """`labelled_check` of kitti_odometry_00_first6 forwards (maps of 1-2 scans) and backwards (3-5 scans)."""
    run = run_folder(DATA / LABELLED, work, weights)
    report = {LABELLED: labelled_check(DATA / LABELLED, run)}
    backwards = reversed_drive(DATA / LABELLED, work / "input" / REVERSED)
    report[REVERSED] = labelled_check(backwards, run_folder(backwards, work, weights))
    return report


def reversed_drive(folder: Path, out: Path) -> Path:
    """`folder`'s scans (and labels) played backwards, as links under `out`: frame k becomes frame N-1-k."""
    scans = sorted((folder / "velodyne").glob("*.bin"))
    for sub in ("velodyne", "labels"):
        (out / sub).mkdir(parents=True, exist_ok=True)
    for k, scan in enumerate(scans):
        target = f"{len(scans) - 1 - k:06d}"
        (out / "velodyne" / f"{target}.bin").symlink_to(scan.resolve())
        label = folder / "labels" / f"{scan.stem}.label"
        if label.is_file():
            (out / "labels" / f"{target}.label").symlink_to(label.resolve())
    return out


def moving_share(run: Path, kind: str = "scan") -> list[float]:
    """Percent of each scan's points labelled moving."""
    files = sorted((run / "labels" / kind).glob("*.label"))
    return [100.0 * float(np.mean(read_labels(f) == MOVING_LABEL)) for f in files]


def motion_consistency(folder: Path, run: Path, gap: int = 5, still: float = 0.15, moved: float = 0.5) -> dict:
    """Label-free check of the scan labels on a real drive, points 3-30 m from the sensor.

    With the run's poses, a point is `still` when scans `gap` before and after have a point within
    `still` m of it (world frame), and `moved` when both are farther than `moved` m. Reports the share
    predicted moving, the share of predictions that are still and the share of moved points predicted
    moving (a recall proxy). `still` is not "static": the side of a vehicle moving along itself has
    points within 0.15 m in both scans (kitti_traffic_78's right lane, cars crawling at 1-2 m/s), so the
    still share bounds the false positives from above and rises with the recall of slow traffic.
    """
    poses = read_kitti_poses(run / "poses_kitti.txt")
    stems = [p.stem for p in sorted((folder / "velodyne").glob("*.bin"))]

    def world(i: int) -> tuple[np.ndarray, np.ndarray]:
        xyz = read_scan(folder / "velodyne" / f"{stems[i]}.bin")[:, :3].astype(np.float64)
        return xyz @ poses[i][:3, :3].T + poses[i][:3, 3], xyz

    n = predicted = predicted_still = moved_points = moved_predicted = 0
    for i in range(gap, len(stems) - gap, 3):
        points, local = world(i)
        before, _ = cKDTree(world(i - gap)[0]).query(points)
        after, _ = cKDTree(world(i + gap)[0]).query(points)
        radius = np.hypot(local[:, 0], local[:, 1])
        near = (radius > 3) & (radius < 30)
        is_still = near & (before < still) & (after < still)
        is_moved = near & (before > moved) & (after > moved)
        label = read_labels(run / "labels" / "scan" / f"{stems[i]}.label") == MOVING_LABEL
        n, predicted = n + near.sum(), predicted + (label & near).sum()
        predicted_still += (label & is_still).sum()
        moved_points, moved_predicted = moved_points + is_moved.sum(), moved_predicted + (label & is_moved).sum()
    return {
        "predicted_moving": 100.0 * predicted / max(n, 1),
        "moved": 100.0 * moved_points / max(n, 1),
        "predictions_still": 100.0 * predicted_still / max(predicted, 1),
        "moved_predicted": 100.0 * moved_predicted / max(moved_points, 1),
    }


def render(folder: Path, run: Path, names: list[str], shares: dict[str, list[float]], path: Path) -> None:
    """Bird's-eye views (40 m around the sensor, moving in red) of `names`, and the moving share along each drive."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    figure, axes = plt.subplots(1, len(names) + 1, figsize=(5.5 * (len(names) + 1), 5.5))
    for ax, name in zip(axes, names, strict=False):
        points = read_scan(folder / "velodyne" / f"{name}.bin")
        moving = read_labels(run / "labels" / "scan" / f"{name}.label") == MOVING_LABEL
        near = (np.abs(points[:, :2]) < 40).all(1)
        ax.scatter(*points[near & ~moving, :2].T, s=0.05, c="0.5", linewidths=0, rasterized=True)
        ax.scatter(*points[near & moving, :2].T, s=0.4, c="red", linewidths=0, rasterized=True)
        ax.set(title=f"{folder.name} scan {name}: {moving.mean() * 100:.2f} % moving", aspect="equal")
    for label, values in shares.items():
        axes[-1].plot(values, label=label)
    axes[-1].set(xlabel="scan", ylabel="points predicted moving (%)", title="moving share along the drive")
    axes[-1].legend()
    figure.tight_layout()
    with atomic_path(path) as tmp:
        figure.savefig(tmp, dpi=100)
    plt.close(figure)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--weights", type=Path, nargs="+", default=[None], help="mosmap checkpoint(s) (default: the shipped weights)"
    )
    parser.add_argument("--out", type=Path, default=Path("docs/real_scans"))
    parser.add_argument(
        "--labelled-only", action="store_true", help="only odometry 00 forwards and backwards, a line per checkpoint"
    )
    args = parser.parse_args()
    folders = [LABELLED] if args.labelled_only else [LABELLED, *UNLABELLED]
    missing = [str(DATA / name) for name in folders if not (DATA / name / "velodyne").is_dir()]
    if missing:
        parser.error(f"no real scans at {', '.join(missing)} (set MOSMAP_DATA to the folder holding them)")
    absent = [str(w) for w in args.weights if w is not None and not w.is_file()]
    if absent:
        parser.error(f"no weights file {', '.join(absent)}")
    if args.labelled_only:
        print("| weights | frames 1-2: static marked moving % / recall % | backwards, frames 2-0 |\n|---|---|---|")
        for weights in args.weights:
            with tempfile.TemporaryDirectory() as work:
                odo = labelled_checks(weights, Path(work))
            cells = [f"{odo[n]['scan']['false_positive_rate']:.3f} / {odo[n]['scan']['recall']:.1f}" for n in odo]
            print(f"| {weights or 'shipped'} | {cells[0]} | {cells[1]} |", flush=True)
        return
    if len(args.weights) != 1:
        parser.error(
            "the full check (renders, real_scans.json) takes one --weights; compare several with --labelled-only"
        )
    weights = args.weights[0]
    with tempfile.TemporaryDirectory() as work:
        report = labelled_checks(weights, Path(work))
        for name in UNLABELLED:
            run = run_folder(DATA / name, Path(work), weights)
            shares = {kind: moving_share(run, kind) for kind in ("scan", "belief")}
            report[name] = {
                kind: {"median": float(np.median(v)), "max": float(np.max(v)), "per_scan": v}
                for kind, v in shares.items()
            }
            report[name]["motion_consistency"] = motion_consistency(DATA / name, run)
            stems = [p.stem for p in sorted((DATA / name / "velodyne").glob("*.bin"))]
            picks = [stems[int(i)] for i in np.linspace(len(stems) // 4, len(stems) - 1, 3)]
            render(DATA / name, run, picks, shares, args.out / f"{name}.png")
    write_json_atomic(args.out / "real_scans.json", report)
    print("| check | scan labels | belief labels |\n|---|---|---|")
    for name, frames in ((LABELLED, "frames 1-2"), (REVERSED, "backwards, frames 2-0")):
        odo = report[name]
        for key, text in (("false_positive_rate", "static marked moving (%)"), ("recall", "motorcyclist recall (%)")):
            print(f"| odometry 00 {frames}: {text} | {odo['scan'][key]:.3f} | {odo['belief'][key]:.3f} |")
    for name in UNLABELLED:
        r = report[name]
        print(
            f"| {name}: moving share median / max (%) | {r['scan']['median']:.2f} / {r['scan']['max']:.2f} | "
            f"{r['belief']['median']:.2f} / {r['belief']['max']:.2f} |"
        )
        m = r["motion_consistency"]
        print(
            f"| {name}, 3-30 m: predicted moving / of them still / moved points predicted moving (%) | "
            f"{m['predicted_moving']:.2f} / {m['predictions_still']:.1f} / {m['moved_predicted']:.1f} | - |"
        )


if __name__ == "__main__":
    main()
