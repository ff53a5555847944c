"""Score a trained checkpoint on unseen simulated drives per sensor and ship it as mos/weights/default.pt.

    python -m tools.ship_weights RUN_DIR --val DRIVE... [--every 4] [--cache DIR] [--dry-run]

RUN_DIR is a `mosmap train` output (best.pt, config.yaml, history.jsonl). Every `--every`-th scan of each
validation drive is predicted as the pipeline predicts it (odometry replay, local map before the scan)
and scored per sensor, and the first 5 scans of each drive separately (short maps). Writes
mos/weights/default.pt (the weights, their MOS config and provenance) and mos/weights/default.json
(training data, steps, wall time, the validation table, the git commit); prints the table.
"""

import argparse
import json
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


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run_dir", type=Path)
    parser.add_argument("--val", type=Path, nargs="+", required=True)
    parser.add_argument("--every", type=int, default=4)
    parser.add_argument("--cache", type=Path, default=None)
    parser.add_argument("--dry-run", action="store_true", help="score and print, ship nothing")
    args = parser.parse_args()
    state_dict, config, provenance = load_checkpoint(args.run_dir / "best.pt")
    model = ScanToMapMOS(config, network_from_state_dict(state_dict, str(args.run_dir / "best.pt")))
    table = validate(model, args.val, args.cache or args.run_dir / "cache", args.every)
    print("| validation | IoU | precision | recall | static marked moving (%) |\n|---|---|---|---|---|")
    for name, v in table.items():
        print(
            f"| {name} | {v['iou']:.1f} | {v['precision']:.1f} | {v['recall']:.1f} | {v['false_positive_rate']:.3f} |"
        )
    if args.dry_run:
        return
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
