"""Score a trained checkpoint on unseen simulated drives per sensor and ship it as mos/weights/default.pt.

    python -m tools.ship_weights CANDIDATE --val DRIVE... [--every 4] [--cache DIR] [--no-real] [--dry-run]
        [--force REASON]

CANDIDATE is a `mosmap train` output folder (its best.pt is scored) or a checkpoint file (e.g. one of
`tools.average_weights`). Every `--every`-th scan of each
validation drive is predicted as the pipeline predicts it (odometry replay, local map before the scan)
and scored per sensor, and the first 5 scans of each drive separately (short maps); the moving points'
recall is also split by the simulated agent's behaviour (agents.json: queue, lead, oncoming, ...), which
says which kinds of motion the model misses. The shipped
mos/weights/default.pt is scored on the same scans and both are printed side by side, and both run the
labelled real check of `tools.real_scan_checks` (KITTI odometry 00 frames 1-2: static points marked
moving, the motorcyclist's recall; `--no-real` skips it, and without that flag missing data is an error).
The rule, real scans first: a candidate that marks REAL_FP_TARGET % or more of those static points moving
does not ship; one under it ships when its mean IoU over the sensors (those whose scans hold moving
points) is higher, or, when the shipped weights miss the target, when it keeps OUTRIGHT_SHARE of their mean
IoU. The verdict is printed (also with `--dry-run`); `--force REASON` ships a refused candidate, the
reason and the overridden refusal recorded. Shipping
writes mos/weights/default.pt (the weights, their MOS config and provenance) and mos/weights/default.json
(`tools.provenance.weights_document`: the drives by what regenerates them, the runs behind the weights in one flat
list with each checkpoint's name and hash, the validation tables, the git commit; no path of this machine).
"""

import argparse
import json
import math
import subprocess
import tempfile
from collections import defaultdict
from pathlib import Path

import numpy as np

from mapping.io.semantic_kitti import SemanticKittiSequence
from mapping.training_data import load_replayed
from mos.checkpoint import checkpoint_ref, drive_record, load_checkpoint, network_from_state_dict, save_checkpoint
from mos.metrics import MOVING, IoUCounts
from mos.predictor import DEFAULT_WEIGHTS, ScanToMapMOS
from mosmap_common import DataError, write_json_atomic
from tools.parity import DATA
from tools.provenance import upgrade, weights_document
from tools.real_scan_checks import LABELLED, labelled_check, run_folder

FIRST_SCANS = 5
REAL_FP_TARGET = 0.3  # % of the labelled real frames' static points a scan prediction may mark moving
OUTRIGHT_SHARE = 0.9  # of the shipped mean IoU a candidate keeps to replace weights that miss REAL_FP_TARGET


def simulated_drive(folder: Path) -> tuple[str, dict[int, str]]:
    """A simulated drive's sensor name and instance id -> behaviour of each agent, from its agents.json
    (written by `mosmap simulate`)."""
    document = json.loads((folder / "agents.json").read_text())
    return document["sensor"]["name"], {agent["instance"]: agent["behaviour"] for agent in document["agents"]}


def validate(model: ScanToMapMOS, drives: list[Path], cache: Path, every: int) -> tuple[dict, dict]:
    """Moving IoU / precision / recall per sensor: all sampled scans, and the first 5 scans of each drive;
    and over all sampled scans, the moving points' recall per agent behaviour ({behaviour: counts})."""
    counts, behaviours = defaultdict(IoUCounts), defaultdict(IoUCounts)
    for root in drives:
        sequence = SemanticKittiSequence(root)
        replayed = load_replayed(sequence, cache)
        sensor, behaviour_of = simulated_drive(sequence.folder)
        for index in sorted(set(range(0, len(replayed), every)) | set(range(min(FIRST_SCANS, len(replayed))))):
            s = replayed.sample(index)
            scan_logits, _ = model.predict(s.scan_xyz, s.map_xyz, s.map_scan, scan_index=s.scan_index)
            predicted = scan_logits > 0
            if index < FIRST_SCANS:
                counts[f"{sensor}, first {FIRST_SCANS} scans"].add(predicted, s.scan_targets)
            if index % every:
                continue
            counts[sensor].add(predicted, s.scan_targets)
            labels = sequence.labels(index)
            instances = labels[replayed.kept(index, len(labels))] >> 16
            moving = s.scan_targets == MOVING
            for instance in np.unique(instances[moving]):
                rows = moving & (instances == instance)
                behaviours[behaviour_of.get(int(instance), "unknown")].add(predicted[rows], s.scan_targets[rows])
    return _as_dicts(counts), _as_dicts(behaviours)


def _as_dicts(table: dict[str, IoUCounts]) -> dict[str, dict]:
    return {name: c.as_dict() for name, c in sorted(table.items())}


def mean_iou(table: dict) -> float:
    """Mean moving IoU over the sensors' all-scan rows: the one number that decides whether weights ship.

    A sensor whose validation scans hold no moving point has no IoU to speak of (0 for every model) and is
    left out; NaN when no sensor has one."""
    rows = [v["iou"] for name, v in table.items() if "first" not in name and v["tp"] + v["fn"] > 0]
    return sum(rows) / len(rows) if rows else float("nan")


def real_frames() -> Path:
    """The labelled real frames' folder; DataError naming it when its labels are missing."""
    folder = DATA / LABELLED
    if not (folder / "labels").is_dir():
        raise DataError(f"{folder / 'labels'}: not found (set MOSMAP_DATA, or --no-real to decide on simulation)")
    return folder


def real_check(weights: Path) -> dict:
    """Scan-label counts of `weights` on the labelled real frames but the first, run as `mosmap run` runs."""
    folder = real_frames()
    with tempfile.TemporaryDirectory() as work:
        return labelled_check(folder, run_folder(folder, Path(work), weights))["scan"]


def refusal(new_score: float, old_score: float, new_real: dict | None, old_real: dict | None) -> str | None:
    """Why the candidate must not ship, or None: it must meet REAL_FP_TARGET on the real frames (when
    measured), then beat the shipped mean IoU; or keep OUTRIGHT_SHARE of it when the shipped weights miss
    the real target. A NaN rate misses the target."""

    def meets(real: dict | None) -> bool:
        return real is None or real["false_positive_rate"] < REAL_FP_TARGET

    if math.isnan(new_score):
        return "no validation drive has a moving point to score"
    if not meets(new_real):
        return (
            f"the candidate marks {new_real['false_positive_rate']:.3f} % of the real frames' static points moving "
            f"(target < {REAL_FP_TARGET} %)"
        )
    if meets(old_real) and new_score <= old_score:
        return f"the candidate's mean IoU {new_score:.1f} does not beat the shipped {old_score:.1f}"
    if not meets(old_real) and new_score < OUTRIGHT_SHARE * old_score:
        return (
            f"the shipped weights miss the real target, but the candidate's mean IoU {new_score:.1f} is under "
            f"{OUTRIGHT_SHARE:.0%} of their {old_score:.1f}"
        )
    return None


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("candidate", type=Path, help="a mosmap train output folder (its best.pt) or a checkpoint")
    parser.add_argument("--val", type=Path, nargs="+", required=True, help="validation drives (after CANDIDATE)")
    parser.add_argument("--every", type=int, default=4, help="score every this many-th scan of a drive")
    parser.add_argument(
        "--cache", type=Path, default=None, help="replay cache (default: cache/ in the run folder, or beside the file)"
    )
    parser.add_argument("--dry-run", action="store_true", help="score and print, ship nothing")
    parser.add_argument("--no-real", action="store_true", help="skip the labelled real check (and its rule)")
    parser.add_argument(
        "--force", metavar="REASON", help="ship even when the rule says no (not without a score), and why"
    )
    args = parser.parse_args()
    if args.force is not None and not args.force.strip():
        parser.error("--force needs a reason")
    try:
        ship(args)
    except DataError as exc:
        raise SystemExit(f"error: {exc}") from None


def ship(args: argparse.Namespace) -> None:
    """Score the candidate and the shipped weights, print both, and ship the candidate if it wins or is forced."""
    candidate = args.candidate / "best.pt" if args.candidate.is_dir() else args.candidate
    cache = args.cache or candidate.parent / "cache"
    state_dict, config, provenance = load_checkpoint(candidate)
    network = network_from_state_dict(state_dict, str(candidate))
    if not args.no_real:
        real_frames()  # before the long validation: missing data fails now
    table, behaviours = validate(ScanToMapMOS(config, network), args.val, cache, args.every)
    shipped, shipped_behaviours = ({}, {})
    if DEFAULT_WEIGHTS.is_file():
        shipped, shipped_behaviours = validate(
            ScanToMapMOS.from_checkpoint(DEFAULT_WEIGHTS), args.val, cache, args.every
        )
    print("| validation | IoU | precision | recall | static marked moving (%) | shipped IoU | shipped FP (%) |")
    print("|---|---|---|---|---|---|---|")
    for name, v in table.items():
        old = shipped.get(name)
        before = f"{old['iou']:.1f} | {old['false_positive_rate']:.3f}" if old else "- | -"
        print(
            f"| {name} | {v['iou']:.1f} | {v['precision']:.1f} | {v['recall']:.1f} | "
            f"{v['false_positive_rate']:.3f} | {before} |"
        )
    print("\n| moving points of agents that | points | recall | shipped recall |")
    print("|---|---|---|---|")
    for name, v in behaviours.items():
        old = f"{shipped_behaviours[name]['recall']:.1f}" if name in shipped_behaviours else "-"
        print(f"| {name} | {v['tp'] + v['fn']} | {v['recall']:.1f} | {old} |")
    new_score, old_score = mean_iou(table), mean_iou(shipped) if shipped else float("-inf")
    print(f"mean IoU over sensors: candidate {new_score:.1f}, shipped " + (f"{old_score:.1f}" if shipped else "none"))
    real = {}
    if not args.no_real:
        real["candidate"] = real_check(candidate)
        if DEFAULT_WEIGHTS.is_file():
            real["previous"] = real_check(DEFAULT_WEIGHTS)
    for name, v in real.items():
        print(
            f"{LABELLED} frames 1-2, {name}: static marked moving {v['false_positive_rate']:.3f} %, "
            f"moving recall {v['recall']:.1f} %"
        )
    reason = refusal(new_score, old_score, real.get("candidate"), real.get("previous"))
    print(f"verdict: {'refused: ' + reason if reason else 'ships'}" + (" (real check skipped)" if args.no_real else ""))
    if args.dry_run:
        return
    if reason and (args.force is None or math.isnan(new_score)):
        raise SystemExit(f"not shipped: {reason}" + ("" if math.isnan(new_score) else " (--force ships it anyway)"))
    commit = subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True).stdout.strip()
    shipped = {
        **upgrade(provenance),
        "validation": table,
        "git_commit": commit,
        "shipped_from": checkpoint_ref(candidate),
    }
    save_checkpoint(DEFAULT_WEIGHTS, network, config, shipped)
    document = weights_document(
        DEFAULT_WEIGHTS,
        shipped,
        git_commit=commit,
        forced=args.force if reason else None,
        overrode=reason,
        val_drives=[drive_record(SemanticKittiSequence(v).folder) for v in args.val],
        validation_during_training=provenance.get("validation"),
        validation=table,
        recall_by_behaviour=behaviours,
        real_check=real or "skipped (--no-real)",
    )
    write_json_atomic(DEFAULT_WEIGHTS.with_suffix(".json"), document)
    print(f"wrote {DEFAULT_WEIGHTS} and {DEFAULT_WEIGHTS.with_suffix('.json')}")


if __name__ == "__main__":
    main()
