"""tools.ship_weights: the number that decides whether weights ship."""

import math

from tools.ship_weights import mean_iou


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
