"""tools.ship_weights: the number that decides whether weights ship, and where a model misses."""

import math

import torch

from mapping.simulation import simulate
from mos import MOSConfig, ScanToMapMOS
from mos.network import MinkUNet14
from tools.ship_weights import agent_behaviours, mean_iou, validate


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


def test_every_scored_moving_point_is_counted_under_its_agents_behaviour(tmp_path):
    drive = simulate(tmp_path / "drive", "vlp32", 9, seed=6)  # a drive with traffic
    torch.manual_seed(0)
    model = ScanToMapMOS(MOSConfig(), MinkUNet14())  # untrained: some moving points found, some missed
    table, behaviours = validate(model, [tmp_path / "drive"], tmp_path / "cache", every=4)

    known = set(agent_behaviours(drive).values())
    assert behaviours and set(behaviours) <= known
    for count in ("tp", "fn"):
        assert sum(v[count] for v in behaviours.values()) == table["vlp32"][count]
    assert table["vlp32"]["tp"] + table["vlp32"]["fn"] > 0
