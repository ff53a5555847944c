"""Sensor effects of the simulator: per-laser calibration and jitter, laser heights, ego body, glass, dropout,
foliage, range noise, mixed pixels and intensity."""

import numpy as np

from mapping.io.semantic_kitti import STATIC_LABEL
from mapping.simulation import SENSORS, optics
from mapping.simulation.meshes import MATERIAL_ID
from mapping.simulation.raycast import _cast, _scene
from mapping.simulation.shapes import ego_body_mesh


def elevations(directions: np.ndarray) -> np.ndarray:
    return np.degrees(np.arcsin(np.clip(directions[..., 2], -1, 1)))


def test_a_unit_has_uneven_laser_spacing_and_every_shot_jitters():
    sensor = SENSORS["hdl64"]
    nominal = elevations(sensor.firing(0, np.random.default_rng(0))[1])
    calibration = sensor.calibrate(np.random.default_rng(1))
    first = elevations(sensor.firing(0, np.random.default_rng(2), calibration)[1])
    second = elevations(sensor.firing(0, np.random.default_rng(3), calibration)[1])
    error = first.mean(axis=0) - nominal[0]
    assert 0.02 < error.std() < 0.08, "per-laser elevation errors of a few hundredths of a degree"
    np.testing.assert_allclose(second.mean(axis=0) - nominal[0], error, atol=0.003), "the unit's errors stay put"
    assert 0.01 < (first - second).std() / np.sqrt(2) < 0.03, "fresh jitter every shot"
    other = elevations(sensor.firing(0, np.random.default_rng(2), sensor.calibrate(np.random.default_rng(9)))[1])
    assert np.abs(other.mean(axis=0) - first.mean(axis=0)).max() > 0.02, "another unit, other errors"


def test_lasers_sit_above_the_origin_in_two_blocks():
    heights = SENSORS["hdl64"].emitters()[:, 2]
    assert (
        heights.shape == (64,) and np.all(heights[:32] > 0.19) and np.all((heights[32:] > 0.1) & (heights[32:] < 0.13))
    )


def test_ego_body_blocks_steep_rays_behind_but_not_to_the_sides():
    sensor = SENSORS["hdl64"]
    scene = _scene(ego_body_mesh(sensor))
    steepest = np.deg2rad(sensor.elevations_deg[-1])
    azimuth = np.deg2rad([0.0, 180.0, 90.0, -90.0])
    directions = np.column_stack(
        [np.cos(azimuth) * np.cos(steepest), np.sin(azimuth) * np.cos(steepest), np.full(4, np.sin(steepest))]
    )
    origins = np.tile(sensor.emitters()[-1], (4, 1))
    t, _, _ = _cast(scene, origins, directions)
    assert np.isfinite(t[1]) and t[1] < 3.0, "behind the sensor the car body is in the way"
    assert not np.isfinite(t[2:]).any(), "to the sides the rays reach the road"


def test_ego_body_points_are_static_near_the_sensor_and_few(tmp_path):
    from mapping.io.semantic_kitti import SemanticKittiSequence
    from mapping.simulation import simulate

    simulate(tmp_path, "hdl64", 3, seed=4)
    sequence = SemanticKittiSequence(tmp_path)
    near = total = 0
    for k in range(3):
        points, labels = sequence.scan(k), sequence.labels(k)
        distance = np.linalg.norm(points[:, :3], axis=1)
        world = labels >> 16 == 0  # not on an agent (a cyclist being overtaken passes close)
        assert np.all(labels[world & (distance < 2.5)] & 0xFFFF == STATIC_LABEL)
        near += (world & (distance < 2.0)).sum()
        total += len(points)
    assert 0 < near < 0.001 * total, "a few returns from the carrier car, as on KITTI (0.02-0.04 % within 2 m)"


def test_dark_specular_paint_drops_out_where_light_paint_returns():
    sensor = SENSORS["hdl64"]
    t, cos = np.full(1000, 20.0), np.full(1000, 0.5)
    dark = optics.keep_probability(sensor, t, np.full(1000, MATERIAL_ID["paint_dark"]), cos)
    light = optics.keep_probability(sensor, t, np.full(1000, MATERIAL_ID["paint"]), cos)
    assert dark.mean() < 0.5 < light.mean()


def test_glass_lets_most_rays_through_and_foliage_speckles_from_scan_to_scan():
    t = np.full(20_000, 10.0)
    _, passes = optics.penetrate(t, np.full(len(t), MATERIAL_ID["glass"]), np.random.default_rng(0))
    assert 0.75 < passes.mean() < 0.95
    foliage = np.full(len(t), MATERIAL_ID["foliage"])
    first, _ = optics.penetrate(t, foliage, np.random.default_rng(1))
    second, _ = optics.penetrate(t, foliage, np.random.default_rng(2))
    assert first.min() >= 10.0 and 0.3 < np.median(first - 10.0) < 0.5 and np.abs(first - second).mean() > 0.2
    asphalt, passes = optics.penetrate(t, np.full(len(t), MATERIAL_ID["asphalt"]), np.random.default_rng(3))
    assert np.array_equal(asphalt, t) and not passes.any()


def test_range_noise_grows_with_range_and_grazing_incidence():
    sensor = SENSORS["hdl64"]
    rng = np.random.default_rng(0)
    n = 20_000
    near = optics.range_noise(sensor, np.full(n, 5.0), np.ones(n), rng).std()
    far = optics.range_noise(sensor, np.full(n, 80.0), np.ones(n), rng).std()
    grazing = optics.range_noise(sensor, np.full(n, 20.0), np.full(n, 0.3), rng).std()
    head_on = optics.range_noise(sensor, np.full(n, 20.0), np.ones(n), rng).std()
    assert near < far and head_on < grazing


def test_mixed_pixels_fall_between_the_two_sides_of_a_depth_edge():
    t = np.array([[10.0], [10.0], [30.0], [30.0]]).repeat(200, axis=1)
    mixed = optics.mix_edges(t, np.ones((3, 200), dtype=bool), np.random.default_rng(0))
    between = (mixed > 10.5) & (mixed < 29.5)
    assert between[2].mean() > 0.2 and not between[[0, 1, 3]].any(), "only the far side of the edge mixes"


def test_retro_reflectors_are_bright_and_kitti_road_intensity_falls_with_range():
    sensor, rng = SENSORS["hdl64"], np.random.default_rng(0)
    road = np.full(500, MATERIAL_ID["asphalt"])
    near = optics.intensity(sensor, np.full(500, 8.0), road, np.full(500, 0.2), rng)
    far = optics.intensity(sensor, np.full(500, 60.0), road, np.full(500, 0.03), rng)
    sign = optics.intensity(sensor, np.full(500, 20.0), np.full(500, MATERIAL_ID["sign"]), np.full(500, 0.5), rng)
    assert 0.2 < np.median(near) < 0.32 and np.median(far) < 0.5 * np.median(near) and np.median(sign) > 0.9


def empty_runs(empty: np.ndarray) -> np.ndarray:
    """Lengths of the runs of True along each row of `empty` (rows: lasers, columns: firings)."""
    edges = np.diff(np.pad(empty.astype(np.int8), ((0, 0), (1, 1))), axis=1)
    return np.nonzero(edges == -1)[1] - np.nonzero(edges == 1)[1]


def test_dropouts_come_in_runs_along_a_ring_at_the_same_rate():
    draws = optics.ring_uniform((2083, 64), np.random.default_rng(0))
    assert 0.48 < draws.mean() < 0.52 and 0.28 < (draws < 0.3).mean() < 0.32, "uniform: the rates stay"
    lost = (draws > 0.7).T  # a surface returning 70 % of the rays
    independent = 1 / 0.7  # mean run of losses drawn independently
    assert empty_runs(lost).mean() > 2.5 * independent, "runs along the ring"
    neighbours = np.corrcoef(draws[:, :-1].ravel(), draws[:, 1:].ravel())[0, 1]
    assert abs(neighbours) < 0.02, "lasers drop out independently of each other"


def test_empty_pixels_of_a_scan_come_in_runs_like_kittis(tmp_path):
    from benchmarks.realism_statistics import range_image_statistics
    from mapping.io.semantic_kitti import SemanticKittiSequence
    from mapping.simulation import simulate

    simulate(tmp_path, "hdl64", 2, seed=5, layout="grid")
    sequence = SemanticKittiSequence(tmp_path)
    for k in range(2):
        stats = range_image_statistics(sequence.scan(k)[:, :3].astype(np.float64), 64, 2083)
        # KITTI: 14-21 % empty, mean run 2.95-4.63, 64-78 % of empty pixels in runs of 5 or more; independent
        # dropouts gave a mean run of 1.9-2.1 and 39-47 %
        assert 0.14 < stats["empty_pixels"] < 0.23
        assert stats["empty_run_length"] > 2.4 and stats["empty_in_long_runs"] > 0.55
