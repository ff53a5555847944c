"""Simulate the drives the shipped MOS model trains and validates on: all five sensors, many seeds.

    python tools/make_training_drives.py DATA_DIR [--set train|val|all] [--scale 1.0] [--train-seed-base 1000]
                                         [--sensors livox-mid40 ...]

Writes one SemanticKITTI root a drive, DATA_DIR/{train,val}/<sensor>-s<seed>-n<scans>/sequences/00;
drives already there are kept (rerun to continue an interrupted run). Validation seeds never occur
in training. `--scale` multiplies the number of drives of each sensor (at least one each);
`--train-seed-base` draws a fresh training set (new seeds and layouts, same plan) for a run that has
seen the default one many times. `--sensors` writes only those sensors' drives of the set, with the
seeds the whole set gives them (with `--scale` and a fresh seed base: more drives of a weak sensor).
Prints the list of drives as JSON (what mos/weights/default.json records).
"""

import argparse
import json
from pathlib import Path

from rich.progress import Progress

from mapping.simulation import simulate

# (sensor, drives, scans): long hdl64 drives give the map histories of slow, long real drives.
TRAIN_PLAN = [
    ("hdl64", 8, 150),
    ("hdl64", 3, 320),
    ("vlp32", 3, 150),
    ("os1-128", 3, 150),
    ("livox-mid40", 2, 150),
    ("livox-avia", 2, 150),
]
# The second vlp32 drive (seed 900006 at --scale 1) is there because the first draws an empty street:
# no moving point to score.
VAL_PLAN = [
    ("hdl64", 2, 80),
    ("vlp32", 1, 60),
    ("os1-128", 1, 60),
    ("livox-mid40", 1, 60),
    ("livox-avia", 1, 60),
    ("vlp32", 1, 60),
]
TRAIN_SEED_BASE, VAL_SEED_BASE = 1000, 900000


def drives(plan: list[tuple[str, int, int]], seed_base: int, scale: float) -> list[tuple[str, int, int]]:
    """(sensor, seed, scans) of every drive of `plan`, seeds counted up from `seed_base`."""
    out, seed = [], seed_base
    for sensor, count, scans in plan:
        for _ in range(max(1, round(count * scale))):
            out.append((sensor, seed, scans))
            seed += 1
    return out


MAX_SCALE = 100.0


def positive_scale(text: str) -> float:
    """--scale's value: a number in (0, MAX_SCALE] (nan and inf break the drive counts; a huge one plans days)."""
    try:
        value = float(text)
    except ValueError:
        value = float("nan")
    if not 0 < value <= MAX_SCALE:
        raise argparse.ArgumentTypeError(f"{text}: must be a number above 0 and at most {MAX_SCALE:g}")
    return value


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("data_dir", type=Path)
    parser.add_argument("--set", choices=("train", "val", "all"), default="all")
    parser.add_argument("--scale", type=positive_scale, default=1.0)
    parser.add_argument("--train-seed-base", type=int, default=TRAIN_SEED_BASE)
    known = sorted({sensor for sensor, _, _ in TRAIN_PLAN + VAL_PLAN})
    parser.add_argument("--sensors", nargs="+", choices=known, default=known, help="write only these sensors' drives")
    args = parser.parse_args()
    plan = []
    if args.set in ("train", "all"):
        train = drives(TRAIN_PLAN, args.train_seed_base, args.scale)
        if args.train_seed_base < 0 or train[-1][1] >= VAL_SEED_BASE:
            parser.error(
                f"--train-seed-base {args.train_seed_base}: its seeds run to {train[-1][1]}; "
                f"they must lie in [0, {VAL_SEED_BASE}), below the validation seeds"
            )
        plan += [("train", *d) for d in train]
    if args.set in ("val", "all"):
        plan += [("val", *d) for d in drives(VAL_PLAN, VAL_SEED_BASE, args.scale)]
    plan = [drive for drive in plan if drive[1] in args.sensors]
    written = []
    with Progress() as bar:
        overall = bar.add_task("drives", total=len(plan))
        for role, sensor, seed, scans in plan:
            root = args.data_dir / role / f"{sensor}-s{seed}-n{scans}"
            if not (root / "sequences" / "00" / "agents.json").is_file():
                task = bar.add_task(root.name, total=scans)
                simulate(
                    root, sensor, scans, seed, progress=lambda done, _n, task=task: bar.update(task, completed=done)
                )
                bar.remove_task(task)
            written.append({"set": role, "sensor": sensor, "seed": seed, "scans": scans, "root": str(root)})
            bar.advance(overall)
    print(json.dumps(written, indent=1))


if __name__ == "__main__":
    main()
