"""Street layouts: the seed's choice, curved, angled and multi-lane streets, and a scene and traffic that follow
them (nothing static in the lanes, agents on roads and sidewalks, traffic in every lane of an arterial)."""

import numpy as np
import pytest

from mapping.simulation.drive import build_world, draw_layout
from mapping.simulation.layouts import LAYOUTS, MIN_CROSSING
from mapping.simulation.sensors import SENSORS
from mapping.simulation.streets import LANE_WIDTH
from mapping.simulation.vehicles import VehicleBody
from tests.street_scenes import LANE_BAND, in_lanes

SCANS = 120


@pytest.fixture(scope="module")
def worlds():
    return {layout: build_world(SENSORS["hdl64"], SCANS, 1, layout) for layout in LAYOUTS}


def during(trajectory) -> slice:
    return slice(0, int(SCANS * 0.1 / trajectory.dt) + 1)


def test_each_seed_draws_one_layout_and_every_layout_occurs():
    drawn = [draw_layout(seed) for seed in range(40)]
    assert set(drawn) == set(LAYOUTS)
    assert drawn == [draw_layout(seed) for seed in range(40)]


def test_streets_meet_at_35_degrees_or_more(worlds):
    for layout, world in worlds.items():
        assert world.network.junctions, layout
        sines = [world.network.crossing_sine(j) for j in world.network.junctions]
        assert min(sines) > np.sin(MIN_CROSSING) - 0.01, layout
    angled = worlds["angled"].network
    assert min(angled.crossing_sine(j) for j in angled.junctions) < np.sin(np.deg2rad(76)), "oblique junctions"


@pytest.mark.parametrize("seed", [2, 3])
def test_on_a_curved_layout_the_ego_path_curves(seed):
    world = build_world(SENSORS["hdl64"], 300, seed, "curved")
    heading = world.ego.yaw[: int(30.0 / world.ego.dt)]
    assert np.degrees(np.ptp(heading)) > 30
    main = world.network.streets[0]
    assert main.centre.curvature().max() > 1 / 130, "the road itself bends"
    np.testing.assert_allclose(world.ego.position[int(0.1 / world.ego.dt), :2], 0.0, atol=1e-6)


def surface_samples(world, spacing: float = 0.5) -> np.ndarray:
    """Points (N,3) on the static mesh's triangles that rise above the ground, about `spacing` metres apart."""
    mesh = world.static_mesh
    corners = mesh.vertices[mesh.triangles]
    ground = world.terrain.hills(corners[..., 0], corners[..., 1])
    rising = (corners[..., 2] - ground).max(axis=1) > LANE_BAND[0]
    corners = corners[rising]
    area = 0.5 * np.linalg.norm(np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0]), axis=1)
    count = np.maximum(1, np.ceil(area / spacing**2)).astype(np.int64)
    rng = np.random.default_rng(0)
    owner = np.repeat(np.arange(len(corners)), count)
    u, v = rng.random((2, len(owner)))
    flip = u + v > 1
    u, v = np.where(flip, 1 - u, u), np.where(flip, 1 - v, v)
    a, b, c = corners[owner, 0], corners[owner, 1], corners[owner, 2]
    return a + u[:, None] * (b - a) + v[:, None] * (c - a)


@pytest.mark.parametrize("layout", LAYOUTS)
def test_nothing_static_stands_in_the_lanes(worlds, layout):
    world = worlds[layout]
    points = surface_samples(world)
    near = np.linalg.norm(points[:, :2] - world.ego.position[:1, :2], axis=1) < 150
    assert near.sum() > 100_000, "buildings, trees, parked cars"
    assert not in_lanes(world, points[near]).any(), "no facade, tree, pole or parked car across a lane"


@pytest.mark.parametrize("layout", LAYOUTS)
def test_agents_stay_on_roads_and_pedestrians_on_sidewalks_or_crossings(worlds, layout):
    world = worlds[layout]
    for agent in world.agents:
        xy = agent.trajectory.position[during(agent.trajectory), :2]
        place = world.network.locate(xy[:, 0], xy[:, 1])
        if agent.kind == "pedestrian":
            assert (place.back < 0).all(), (agent.id, agent.behaviour)
        else:
            assert (place.kerb < 0).all(), (agent.id, agent.kind, agent.behaviour)


def test_an_arterial_has_two_or_more_lanes_each_way_with_traffic_in_them(worlds):
    world = worlds["arterial"]
    main = world.network.streets[0]
    assert main.lanes >= 2
    used = {1: set(), -1: set()}
    for agent in world.agents:
        if not isinstance(agent.body, VehicleBody):
            continue
        xy = agent.trajectory.position[during(agent.trajectory), :2]
        place = world.network.locate(xy[:, 0], xy[:, 1])
        on_main = (place.street == 0) & (place.covering == 1)
        heading = agent.trajectory.yaw[during(agent.trajectory)]
        along = np.cos(heading - main.heading(place.s))
        for d, a in zip(place.d[on_main], along[on_main], strict=True):
            lane = int(abs(d) // LANE_WIDTH)
            if lane < main.lanes and abs(a) > 0.9:
                used[1 if a > 0 else -1].add(lane)
    assert len(used[1]) >= 2 and len(used[-1]) >= 2, used
    moving = [a for a in world.agents if isinstance(a.body, VehicleBody)]
    stop_and_go = [a for a in moving if (a.trajectory.speed[during(a.trajectory)] < 0.1).any()]
    assert len(moving) >= 30 and len(stop_and_go) >= 10, "dense, stopping and going"
