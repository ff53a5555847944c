"""Score a trained checkpoint on unseen simulated drives per sensor and ship it as mos/weights/default.pt.

    python -m tools.ship_weights RUN_DIR --val DRIVE... [--every 4] [--cache DIR] [--dry-run] [--force]

RUN_DIR is a `mosmap train` output (best.pt, config.yaml, history.jsonl). Every `--every`-th scan of each
validation drive is predicted as the pipeline predicts it (odometry replay, local map before the scan)
and scored per sensor, and the first 5 scans of each drive separately (short maps). The shipped
mos/weights/default.pt is scored on the same scans and both are printed side by side; the candidate
ships only when its mean IoU over the sensors (those whose scans hold moving points) is higher (or with
--force). Shipping writes mos/weights/default.pt (the weights, their MOS config and provenance) and
mos/weights/default.json (training data, steps, wall time, the validation table, the git commit).
"""

import argparse
import json
import math
import subprocess
from collections import defaultdict
from pathlib import Path

import yaml

from mapping.io.semantic_kitti import SemanticKittiSequence
from mapping.training_data import load_replayed
from mos.checkpoint import load_checkpoint, network_from_state_dict, save_checkpoint
from mos.metrics import IoUCounts
from mos.predictor import DEFAULT_WEIGHTS, ScanToMapMOS
from mosmap_common import write_text_atomic

FIRST_SCANS = 5


def sensor_of(folder: Path) -> str:
    """The simulated sensor of a drive, from agents.json (written by `mosmap simulate`)."""
    return json.loads((folder / "agents.json").read_text())["sensor"]["name"]


def validate(model: ScanToMapMOS, drives: list[Path], cache: Path, every: int) -> dict:
    """Moving IoU / precision / recall per sensor: all sampled scans, and the first 5 scans of each drive."""
    counts = defaultdict(IoUCounts)
    for root in drives:
        sequence = SemanticKittiSequence(root)
        replayed = load_replayed(sequence, cache)
        sensor = sensor_of(sequence.folder)
        for index in sorted(set(range(0, len(replayed), every)) | set(range(min(FIRST_SCANS, len(replayed))))):
            s = replayed.sample(index)
            scan_logits, _ = model.predict(s.scan_xyz, s.map_xyz, s.map_scan, scan_index=s.scan_index)
            if index % every == 0:
                counts[sensor].add(scan_logits > 0, s.scan_targets)
            if index < FIRST_SCANS:
                counts[f"{sensor}, first {FIRST_SCANS} scans"].add(scan_logits > 0, s.scan_targets)
    return {name: c.as_dict() for name, c in sorted(counts.items())}


def load_model(path: Path) -> ScanToMapMOS:
    """The network of a mosmap checkpoint, ready to predict as the pipeline does."""
    state_dict, config, _ = load_checkpoint(path)
    return ScanToMapMOS(config, network_from_state_dict(state_dict, str(path)))


def mean_iou(table: dict) -> float:
    """Mean moving IoU over the sensors' all-scan rows: the one number that decides whether weights ship.

    A sensor whose validation scans hold no moving point has no IoU to speak of (0 for every model) and is
    left out; NaN when no sensor has one."""
    rows = [v["iou"] for name, v in table.items() if "first" not in name and v["tp"] + v["fn"] > 0]
    return sum(rows) / len(rows) if rows else float("nan")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run_dir", type=Path)
    parser.add_argument("--val", type=Path, nargs="+", required=True)
    parser.add_argument("--every", type=int, default=4)
    parser.add_argument("--cache", type=Path, default=None)
    parser.add_argument("--dry-run", action="store_true", help="score and print, ship nothing")
    parser.add_argument("--force", action="store_true", help="ship even when the shipped weights score higher")
    args = parser.parse_args()
    cache = args.cache or args.run_dir / "cache"
    table = validate(load_model(args.run_dir / "best.pt"), args.val, cache, args.every)
    shipped = validate(load_model(DEFAULT_WEIGHTS), args.val, cache, args.every) if DEFAULT_WEIGHTS.is_file() else {}
    print("| validation | IoU | precision | recall | static marked moving (%) | shipped IoU | shipped FP (%) |")
    print("|---|---|---|---|---|---|---|")
    for name, v in table.items():
        old = shipped.get(name)
        before = f"{old['iou']:.1f} | {old['false_positive_rate']:.3f}" if old else "- | -"
        print(
            f"| {name} | {v['iou']:.1f} | {v['precision']:.1f} | {v['recall']:.1f} | "
            f"{v['false_positive_rate']:.3f} | {before} |"
        )
    new_score, old_score = mean_iou(table), mean_iou(shipped) if shipped else float("-inf")
    print(f"mean IoU over sensors: candidate {new_score:.1f}, shipped {old_score:.1f}")
    if args.dry_run:
        return
    if math.isnan(new_score):
        raise SystemExit("not shipped: no validation drive has a moving point to score")
    if new_score <= old_score and not args.force:
        raise SystemExit("not shipped: the candidate does not beat the shipped weights (--force ships it anyway)")
    state_dict, config, provenance = load_checkpoint(args.run_dir / "best.pt")
    run_config = yaml.safe_load((args.run_dir / "config.yaml").read_text())
    commit = subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True).stdout.strip()
    document = {
        "weights": DEFAULT_WEIGHTS.name,
        "source": "mosmap train on simulated drives (tools/make_training_drives.py)",
        "train_drives": run_config["train"],
        "val_drives": [str(v) for v in args.val],
        "steps": provenance.get("step"),
        "epochs": provenance.get("epoch"),
        "samples_seen": provenance.get("samples_seen"),
        "wall_hours": round(provenance.get("wall_s", 0.0) / 3600, 2),
        "train_config": provenance.get("train_config"),
        "validation_during_training": provenance.get("validation"),
        "validation": table,
        "git_commit": commit,
    }
    network = network_from_state_dict(state_dict, str(args.run_dir / "best.pt"))
    save_checkpoint(DEFAULT_WEIGHTS, network, config, {**provenance, "validation": table, "git_commit": commit})
    write_text_atomic(DEFAULT_WEIGHTS.with_suffix(".json"), json.dumps(document, indent=1))
    print(f"wrote {DEFAULT_WEIGHTS} and {DEFAULT_WEIGHTS.with_suffix('.json')}")


if __name__ == "__main__":
    main()
