"""The generated world: ego drive, agent behaviours and speeds, parking manoeuvres, gait, scene content."""

import numpy as np
import pytest

from mapping.simulation.agents import MOVING_SPEED
from mapping.simulation.drive import build_world, ego_motion, place_ego
from mapping.simulation.layouts import generate_layout
from mapping.simulation.meshes import MATERIAL_ID
from mapping.simulation.raycast import AgentAtlas
from mapping.simulation.sensors import SENSORS
from mapping.simulation.streets import CURB_HEIGHT, LANE_WIDTH, PARKING_WIDTH
from mapping.simulation.terrain import Terrain
from tests.street_scenes import crossroads

DURATION = 30.0


@pytest.fixture(scope="module")
def world():
    return build_world(SENSORS["hdl64"], int(DURATION / 0.1), seed=0, layout="grid")


def during(agent) -> np.ndarray:
    return agent.trajectory.speed[: int(DURATION / agent.trajectory.dt) + 1]


def test_ego_drive_turns_stops_and_changes_speed():
    rng = np.random.default_rng(5)
    route = place_ego(generate_layout(rng, "grid", 1500.0), rng, 90.0)
    motion = ego_motion(rng, route, 0, 90.0, 0.1)
    speed = np.gradient(motion.s, motion.times)[motion.times < 90]
    _, _, heading = motion.path.at(motion.s[motion.times < 90])
    assert (speed < 0.05).any(), "stops"
    assert speed.max() > 8 and np.percentile(speed[speed > 1], 10) < 0.7 * speed.max(), "speed changes"
    assert np.ptp(heading) > np.pi / 3, "turns"
    assert np.interp(0.1, motion.times, motion.s) == pytest.approx(80.0, abs=1e-6), "at the origin when sweep 0 ends"


def test_agents_cover_every_behaviour_and_all_move_during_the_drive(world):
    behaviours = {agent.behaviour for agent in world.agents}
    assert {"oncoming", "cross", "parks", "leaves_spot", "walks", "crosses_street"} <= behaviours
    assert {"car", "pedestrian", "cyclist"} <= {agent.kind for agent in world.agents}
    for agent in world.agents:
        assert (during(agent) > MOVING_SPEED).any(), f"agent {agent.id} never moves"
    stop_and_go = [a for a in world.agents if (during(a) <= MOVING_SPEED).any() and (during(a) > MOVING_SPEED).any()]
    assert len(stop_and_go) >= 5


def test_agent_speeds_are_realistic(world):
    limits = {"car": 14.5, "van": 14.5, "truck": 14.5, "bus": 14.5, "cyclist": 7.5, "pedestrian": 1.7}
    for agent in world.agents:
        assert agent.trajectory.speed.max() <= limits[agent.kind], (agent.kind, agent.behaviour)


def test_parking_agents_end_in_and_leaving_agents_start_from_a_parking_lane(world):
    parks = [a for a in world.agents if a.behaviour == "parks"]
    leaves = [a for a in world.agents if a.behaviour == "leaves_spot"]
    assert parks and leaves
    parking_offset = LANE_WIDTH + PARKING_WIDTH / 2

    def lateral_offset(xy: np.ndarray) -> float:
        return float(np.abs(world.network.locate(xy[:1], xy[1:2]).d[0]))

    for agent in parks:
        assert agent.trajectory.speed[-1] == 0 and agent.trajectory.speed[0] > 1
        assert lateral_offset(agent.trajectory.position[-1]) == pytest.approx(parking_offset, abs=0.05)
    for agent in leaves:
        assert agent.trajectory.speed[0] == 0 and agent.trajectory.speed.max() > 3
        assert lateral_offset(agent.trajectory.position[0]) == pytest.approx(parking_offset, abs=0.05)


def test_walking_pedestrians_swing_their_legs():
    world = build_world(SENSORS["hdl64"], 50, seed=2, layout="grid")
    atlas = AgentAtlas(world.agents)
    walker = next(a for a in world.agents if a.kind == "pedestrian" and a.trajectory.speed.max() > 1.0)
    entries = atlas.entries_for(walker, walker.trajectory.speed, walker.trajectory.distance)
    walking = walker.trajectory.speed > 1.0
    assert len(np.unique(entries[walking])) >= 5
    standing = walker.trajectory.speed < 0.01
    if standing.any():
        assert np.all(entries[standing] == atlas.first[walker.id] + 4), "legs together at rest"


def test_static_scene_has_the_street_furniture(world):
    materials = np.bincount(world.static_mesh.materials, minlength=len(MATERIAL_ID))
    for name in (
        "asphalt",
        "sidewalk",
        "facade",
        "glass",
        "foliage",
        "bark",
        "metal",
        "sign",
        "wood",
        "concrete",
        "tyre",
    ):
        assert materials[MATERIAL_ID[name]] > 0, name


def test_terrain_has_slopes_and_curbs_but_is_flat_at_the_start():
    network = crossroads()
    terrain = Terrain.generate(np.random.default_rng(0), network, -1.73)
    assert terrain.surface(np.array(0.0), np.array(0.0)) == pytest.approx(-1.73)
    pitch, roll = terrain.slope_angles(np.array([0.0]), np.array([0.0]), np.array([0.0]))
    assert pitch[0] == 0 and roll[0] == 0
    x = np.linspace(-400, 400, 2001)
    heights = terrain.hills(x, np.full_like(x, 1.75))
    assert np.ptp(heights) > 0.5 and np.abs(np.diff(heights) / np.diff(x)).max() < 0.08
    street = network.streets[0]
    inside, outside = street.half_road - 0.05, street.half_road + 0.05
    step = terrain.surface(np.array(60.0), np.array(outside)) - terrain.surface(np.array(60.0), np.array(inside))
    assert step == pytest.approx(CURB_HEIGHT, abs=0.02)


def test_lane_markings_are_dashed_centre_lines_outside_junctions():
    network = crossroads()
    cross = network.streets[1]
    along = np.arange(cross.half_width + 1, 300.0, 0.5)
    on_line = network.on_marking(along, np.zeros_like(along))
    assert 0.3 < on_line.mean() < 0.7, "dashed"
    assert not network.on_marking(along, np.full_like(along, 1.0)).any()
    assert network.on_marking(along, np.full_like(along, LANE_WIDTH)).all(), "solid line along the parking lane"
    assert not network.on_marking(np.array([0.5, cross.half_width - 0.5]), np.zeros(2)).any(), "no paint in junctions"
