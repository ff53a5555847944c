"""Sensor patterns: beam angles, fields of view, non-repetition, and points per scan on a street scene."""

import numpy as np
import pytest

from mapping.io.semantic_kitti import SemanticKittiSequence
from mapping.simulation import SENSORS, simulate

POINTS_PER_SCAN = {
    "hdl64": (80_000, 140_000),
    "vlp32": (15_000, 70_000),
    "os1-128": (60_000, 140_000),
    "livox-mid40": (3_000, 30_000),
    "livox-avia": (10_000, 60_000),
}
SPINNING = {"hdl64": (64, 2.0, -24.9, 0.1), "vlp32": (32, 10.67, -30.67, 0.05), "os1-128": (128, 22.5, -22.5, 0.1)}


def angles(directions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Azimuth and elevation in degrees of unit directions (..., 3)."""
    return np.degrees(np.arctan2(directions[..., 1], directions[..., 0])), np.degrees(
        np.arcsin(np.clip(directions[..., 2], -1, 1))
    )


@pytest.mark.parametrize("name", list(SPINNING))
def test_spinning_pattern_beams_and_revolution(name):
    beams, top, bottom, period = SPINNING[name]
    sensor = SENSORS[name]
    times, directions = sensor.firing(0, np.random.default_rng(0))
    assert directions.shape[1] == beams
    np.testing.assert_allclose(np.linalg.norm(directions, axis=-1), 1.0, atol=1e-12)
    azimuth, elevation = angles(directions)
    assert elevation.max() == pytest.approx(top, abs=1e-3) and elevation.min() == pytest.approx(bottom, abs=1e-3)
    assert np.all(np.diff(elevation[0]) < 0), "beams are ordered top to bottom"
    assert sensor.period == period and times.min() >= 0 and times.max() < period and np.all(np.diff(times) > 0)
    sweep = np.unwrap(np.radians(azimuth[:, 0]))
    assert abs(sweep[-1] - sweep[0]) == pytest.approx(2 * np.pi, rel=0.01), "one column a step over a full revolution"


def test_hdl64_has_kitti_beam_layout():
    elevations = np.asarray(SENSORS["hdl64"].elevations_deg)
    upper, lower = np.diff(elevations[:32]), np.diff(elevations[32:])
    assert np.allclose(upper, -1 / 3, atol=0.01) and np.allclose(lower, -0.52, atol=0.02)


def test_livox_mid40_rosette_fills_a_circular_field_of_view_and_never_repeats():
    sensor = SENSORS["livox-mid40"]
    times, directions = sensor.firing(0, np.random.default_rng(0))
    assert directions.shape == (10_000, 1, 3), "100k points/s for 0.1 s"
    off_axis = np.degrees(np.arccos(np.clip(directions[..., 0], -1, 1)))
    assert off_axis.max() <= 19.2 + 1e-9 and off_axis.max() > 19.0
    assert (off_axis < 2.0).any(), "rosette petals pass through the centre"
    _, next_directions = sensor.firing(1, np.random.default_rng(0))
    assert np.abs(next_directions - directions).max() > 0.05, "the next scan samples other directions"


def test_livox_avia_covers_its_rectangular_field_of_view_with_six_channels():
    sensor = SENSORS["livox-avia"]
    times, directions = sensor.firing(3, np.random.default_rng(0))
    assert directions.shape == (4_000, 6, 3), "240k points/s for 0.1 s in 6 channels"
    azimuth, elevation = angles(directions)
    assert np.abs(azimuth).max() <= 35.2 + 1e-9 and np.abs(azimuth).max() > 0.85 * 35.2
    assert np.abs(elevation).max() <= 38.6 + 1e-9 and np.abs(elevation).max() > 0.85 * 38.6
    assert np.unique(np.round(directions.reshape(-1, 3), 4), axis=0).shape[0] > 0.99 * 24_000


@pytest.mark.parametrize("name", list(SENSORS))
def test_points_per_scan_and_returns_inside_the_field_of_view(tmp_path, name):
    simulate(tmp_path, name, scans=2, seed=1)
    sequence = SemanticKittiSequence(tmp_path)
    low, high = POINTS_PER_SCAN[name]
    for k in range(2):
        points = sequence.scan(k).astype(np.float64)
        assert low <= len(points) <= high, f"{name} scan {k}: {len(points)} points"
        assert len(sequence.labels(k)) == len(points)
        ranges = np.linalg.norm(points[:, :3], axis=1)
        sensor = SENSORS[name]
        assert ranges.min() >= sensor.min_range - 0.1 and ranges.max() <= sensor.max_range + 0.1
        assert 0 <= points[:, 3].min() and points[:, 3].max() <= 1
        azimuth, elevation = angles(points[:, :3] / ranges[:, None])
        if name in SPINNING:
            _, top, bottom, _ = SPINNING[name]
            assert elevation.max() <= top + 0.2 and elevation.min() >= bottom - 0.2
            assert elevation.max() > -2.0, "upper beams hit buildings, trees or agents, not only the road"
        else:
            assert azimuth.min() > -36 and azimuth.max() < 36
