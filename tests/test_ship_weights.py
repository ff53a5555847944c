"""tools.ship_weights: the number that decides whether weights ship, where a model misses, what it records."""

import hashlib
import json
import math
import sys
from collections import Counter

import torch

from mapping.io.semantic_kitti import SemanticKittiSequence, is_moving
from mapping.simulation import simulate
from mapping.simulation.drive import draw_layout
from mapping.training_data import load_replayed
from mos import MOSConfig, ScanToMapMOS
from mos.checkpoint import load_checkpoint, save_checkpoint
from mos.network import MinkUNet14
from tools import ship_weights
from tools.ship_weights import mean_iou, refusal, simulated_drive, validate


def row(iou: float, tp: int, fn: int) -> dict:
    return {"iou": iou, "tp": tp, "fn": fn}


def test_the_mean_leaves_out_first_scans_and_sensors_without_moving_points():
    table = {
        "hdl64": row(60.0, 100, 40),
        "hdl64, first 5 scans": row(10.0, 5, 20),
        "os1-128": row(40.0, 50, 30),
        "vlp32": row(0.0, 0, 0),  # a drive with no moving point: no IoU to speak of
    }
    assert mean_iou(table) == 50.0


def test_no_sensor_with_moving_points_gives_nan():
    assert math.isnan(mean_iou({"vlp32": row(0.0, 0, 0)}))


def test_real_scans_decide_first_then_the_simulated_mean():
    under, over = {"false_positive_rate": 0.2}, {"false_positive_rate": 0.5}
    assert "real frames" in refusal(60.0, 50.0, over, under)  # better in simulation, too many real false positives
    assert refusal(46.0, 50.0, under, over) is None  # the shipped weights miss the real target
    assert "does not beat" in refusal(49.0, 50.0, under, under)
    assert refusal(51.0, 50.0, under, under) is None
    assert refusal(51.0, 50.0, None, None) is None and "does not beat" in refusal(50.0, 50.0, None, None)
    assert "no validation drive" in refusal(float("nan"), 50.0, under, over)
    assert "under 90%" in refusal(40.0, 50.0, under, over)  # replacing weights that miss: keep 90 % of their mean
    nan = {"false_positive_rate": float("nan")}
    assert "real frames" in refusal(60.0, 50.0, nan, under) and refusal(46.0, 50.0, under, nan) is None


def test_every_scored_moving_point_is_counted_under_its_agents_behaviour(tmp_path):
    drive = simulate(tmp_path / "drive", "vlp32", 9, seed=6)  # a drive with traffic
    torch.manual_seed(0)
    model = ScanToMapMOS(MOSConfig(), MinkUNet14())  # untrained: some moving points found, some missed
    table, behaviours = validate(model, [tmp_path / "drive"], tmp_path / "cache", every=4)

    _, behaviour_of = simulated_drive(drive)
    sequence = SemanticKittiSequence(tmp_path / "drive")
    replayed = load_replayed(sequence, tmp_path / "cache")
    expected = Counter()
    for index in (0, 4, 8):
        labels = sequence.labels(index)
        labels = labels[replayed.kept(index, len(labels))]
        for instance in labels[is_moving(labels)] >> 16:
            expected[behaviour_of[int(instance)]] += 1
    assert len(expected) >= 2  # more than one kind of motion in the drive
    assert {name: v["tp"] + v["fn"] for name, v in behaviours.items()} == dict(expected)
    assert sum(v["tp"] for v in behaviours.values()) == table["vlp32"]["tp"]


def test_shipping_writes_strict_schema_2_provenance_without_this_machines_paths(tmp_path, monkeypatch):
    """The ship tool's default.json and default.pt: a candidate whose provenance is schema 1 (nested lineage,
    absolute paths) ships as drive records, checkpoints by name and hash, NaN as null."""
    val = tmp_path / "data" / "sim-v9" / "val" / "vlp32-s900002-n2"
    simulate(val, "vlp32", 2, seed=900002)
    start = {"file": str(tmp_path / "runs" / "start.pt"), "source": "mosmap train", "step": 7}
    schema1 = {
        "source": "mosmap train",
        "started_from": start,
        "train": [str(tmp_path / "data" / "sim-v9" / "train" / "hdl64-s2000-n150" / "sequences" / "00")],
        "step": 40,
        "validation": {"scan": {"iou": float("nan")}},
    }
    candidate = save_checkpoint(tmp_path / "runs" / "v2" / "best.pt", MinkUNet14(), MOSConfig(), schema1)
    weights = tmp_path / "weights" / "default.pt"
    counts = {"iou": 50.0, "precision": 60.0, "recall": 70.0, "false_positive_rate": float("nan"), "tp": 7}
    counts |= {"fp": 1, "fn": 3, "tn": 0}
    monkeypatch.setattr(ship_weights, "DEFAULT_WEIGHTS", weights)
    monkeypatch.setattr(ship_weights, "validate", lambda *_: ({"vlp32": counts}, {"queue": counts}))
    args = ["ship_weights", str(candidate), "--val", str(val), "--no-real"]
    monkeypatch.setattr(sys, "argv", args)
    ship_weights.main()

    document = json.loads((tmp_path / "weights" / "default.json").read_text(), parse_constant=_refuse)
    assert document["schema"] == 2 and str(tmp_path) not in json.dumps(document)
    sha256 = hashlib.sha256(weights.read_bytes()).hexdigest()
    assert document["weights"] == {
        "file": "default.pt",
        "sha256": sha256,
        "shipped_from": {"file": "best.pt", "sha256": hashlib.sha256(candidate.read_bytes()).hexdigest()},
    }
    assert [(r["file"], r["step"]) for r in document["runs"]] == [("start.pt", 7), ("default.pt", 40)]
    assert document["runs"][-1]["started_from"] == {"file": "start.pt", "sha256": None}  # schema 1 recorded none
    assert document["train_drives"] == [
        {"sensor": "hdl64", "seed": 2000, "scans": 150, "layout": draw_layout(2000), "simulator": "sim-v9"}
    ]
    simulated = json.loads((val / "sequences" / "00" / "agents.json").read_text())["simulator"]  # this checkout's
    assert document["val_drives"] == [
        {"sensor": "vlp32", "seed": 900002, "scans": 2, "layout": draw_layout(900002), "simulator": simulated}
    ]
    assert document["validation"]["vlp32"]["false_positive_rate"] is None
    assert document["validation_during_training"] == {"scan": {"iou": None}}
    provenance = load_checkpoint(weights)[2]
    assert provenance["schema"] == 2 and str(tmp_path) not in repr(provenance)


def _refuse(constant: str):
    raise ValueError(f"not strict JSON: {constant}")
