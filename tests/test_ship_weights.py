"""tools.ship_weights: the number that decides whether weights ship, and where a model misses."""

import math
from collections import Counter

import torch

from mapping.io.semantic_kitti import SemanticKittiSequence, is_moving
from mapping.simulation import simulate
from mapping.training_data import load_replayed
from mos import MOSConfig, ScanToMapMOS
from mos.network import MinkUNet14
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
