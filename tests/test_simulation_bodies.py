"""Agent bodies and scene detail: vehicle sizes and openings, people, variety, rough ground, verges, clutter."""

import numpy as np
import pytest

from mapping.simulation.clutter import clutter_item
from mapping.simulation.drive import build_world
from mapping.simulation.ground import GRASS, ROAD, WALK
from mapping.simulation.meshes import MATERIAL_ID
from mapping.simulation.people import PersonBody, sample_person
from mapping.simulation.raycast import _cast, _scene
from mapping.simulation.sensors import SENSORS
from mapping.simulation.terrain import Terrain
from mapping.simulation.vehicles import VehicleBody, sample_vehicle, vehicle_mesh
from tests.street_scenes import crossroads

SIZES = {  # kind: (min, max) of length, width, height in metres
    "car": ((3.6, 5.0), (1.6, 1.9), (1.4, 1.8)),
    "van": ((4.8, 6.2), (1.9, 2.1), (1.9, 2.6)),
    "truck": ((6.0, 10.0), (2.3, 2.55), (2.8, 3.6)),
    "bus": ((10.0, 13.5), (2.5, 2.55), (2.9, 3.3)),
}


@pytest.mark.parametrize("kind", list(SIZES))
def test_vehicles_have_real_world_sizes_and_fit_their_box(kind):
    rng = np.random.default_rng(0)
    bodies = [sample_vehicle(rng, kind) for _ in range(60)]
    dims = np.array([b.dimensions for b in bodies])
    for column, (low, high) in enumerate(SIZES[kind]):
        assert dims[:, column].min() >= low and dims[:, column].max() <= high
        assert np.ptp(dims[:, column]) > 0.4 * (high - low), "spread over the range"
    assert len(np.unique(dims.round(2), axis=0)) == len(bodies), "every vehicle its own shape"
    for body in bodies[:10]:
        vertices = vehicle_mesh(body).vertices
        half = np.array([body.length, body.width]) / 2
        assert np.all(np.abs(vertices[:, :2]) <= half + 0.06) and vertices[:, 2].max() <= body.height + 1e-9


def _hits(body: VehicleBody, origins: np.ndarray, directions: np.ndarray) -> np.ndarray:
    """Material names hit by rays (or 'none')."""
    mesh = vehicle_mesh(body)
    t, primitive, _ = _cast(_scene(mesh), origins, directions)
    names = np.array(list(MATERIAL_ID) + ["none"])
    return names[np.where(np.isfinite(t), mesh.materials[np.minimum(primitive, len(mesh.materials) - 1)], -1)]


def test_cars_have_windows_open_wheel_arches_and_plates():
    car = sample_vehicle(np.random.default_rng(3), "car")
    side = np.array([0.0, -1.0, 0.0])
    rear_axle, front_axle = car.axles
    x0 = -car.length / 2 + car.cabin[0] * car.length + car.rake[1]
    x1 = -car.length / 2 + car.cabin[1] * car.length - car.rake[0]
    window_z = (car.belt + car.height) / 2
    xs = np.linspace(x0 + 0.2, x1 - 0.2, 40)
    window = _hits(car, np.column_stack([xs, np.full(40, 5.0), np.full(40, window_z)]), np.tile(side, (40, 1)))
    assert (window == "glass").mean() > 0.7 and (window == car.paint).any(), "glass between pillars"
    door = _hits(car, np.array([[0.0, 5.0, (car.belt + 2 * car.wheel_radius) / 2 + 0.05]]), side[None])
    assert door[0] == car.paint
    r = car.wheel_radius
    arch = _hits(car, np.array([[front_axle, 5.0, r], [rear_axle + r + 0.035, 5.0, r]]), np.tile(side, (2, 1)))
    assert list(arch) == ["tyre", "tyre"], "the tyre, and the dark liner through the gap of an open arch"
    plate_z = car.clearance + 0.5 * (2 * r + 0.07 - car.clearance) + 0.05
    plate = _hits(car, np.array([[-10.0, 0.0, plate_z], [10.0, 0.0, plate_z]]), np.array([[1.0, 0, 0], [-1.0, 0, 0]]))
    assert list(plate) == ["plate", "plate"]


def test_people_vary_in_height_and_build():
    rng = np.random.default_rng(0)
    people = [sample_person(rng) for _ in range(200)]
    heights = np.array([p.height for p in people])
    assert heights.min() < 1.45 and heights.max() > 1.85 and np.median(heights) == pytest.approx(1.72, abs=0.05)
    assert len({(p.height, p.shoulders) for p in people}) > 0.95 * len(people), "builds rarely repeat"
    assert PersonBody(1.8, 0.5, 0.3, True).dimensions[1] > PersonBody(1.8, 0.38, 0.3, False).dimensions[1]


@pytest.fixture(scope="module")
def worlds():
    return [build_world(SENSORS["hdl64"], 100, seed) for seed in range(3)]


def test_every_drive_has_many_vehicle_shapes_cyclists_and_big_vehicles(worlds):
    busy = 0
    for world in worlds:
        vehicles = [a for a in world.agents if isinstance(a.body, VehicleBody)]
        assert len({a.body.dimensions for a in vehicles}) == len(vehicles), "every vehicle its own body"
        if len(vehicles) >= 6:  # a drive may take place on quiet streets
            busy += 1
            assert len({a.shape for a in vehicles}) >= 3
    assert busy >= 2
    assert sum(any(a.kind == "cyclist" for a in w.agents) for w in worlds) >= 2
    assert sum(any(a.kind in ("bus", "truck") for a in w.agents) for w in worlds) >= 2
    assert any(a.kind == "bus" for w in worlds for a in w.agents)


def test_pedestrians_walk_in_groups_and_cars_queue(worlds):
    behaviours = {a.behaviour for w in worlds for a in w.agents}
    assert {"queue", "rides_ahead"} <= behaviours
    groups = 0
    for world in worlds:
        walkers = [a for a in world.agents if a.kind == "pedestrian"]
        for i, a in enumerate(walkers):
            for b in walkers[i + 1 :]:
                gap = np.linalg.norm(a.trajectory.position - b.trajectory.position, axis=1)
                groups += bool(gap.max() < 2.0 and np.ptp(a.trajectory.position[:, :2], axis=0).max() > 3)
    assert groups >= 2


def test_ground_is_rough_with_potholes_and_streets_have_grass_verges():
    grid = crossroads()
    terrain = Terrain.generate(np.random.default_rng(0), grid, -1.73)
    terrain.flat_radius = 1e9
    mesh = terrain.mesh(-100, 100, -100, 100, rng=np.random.default_rng(1))
    x, y, z = mesh.vertices.T
    offset = z - terrain.surface(x, y)
    kind = grid.surface_kind(x, y)
    assert 0.01 < offset[kind == ROAD].std() < 0.03 and offset[kind == GRASS].std() > offset[kind == ROAD].std()
    assert offset[kind == ROAD].min() < -0.03, "potholes"
    kerb = grid.streets[0].half_road
    assert list(grid.surface_kind(np.full(3, 50.0), np.array([kerb - 0.5, kerb + 0.7, kerb + 3.5]))) == [
        ROAD,
        GRASS,
        WALK,
    ]


def test_street_clutter_is_mostly_small_and_the_scene_holds_it(worlds):
    rng = np.random.default_rng(0)
    extents = np.array([np.ptp(clutter_item(rng).vertices, axis=0) for _ in range(300)])
    assert extents[:, 2].max() < 1.5 and (extents.max(axis=1) < 1.1).mean() > 0.3 and extents.max() < 9.0
    materials = np.bincount(worlds[0].static_mesh.materials, minlength=len(MATERIAL_ID))
    for name in ("plastic", "plate", "paint_dark", "grass", "foliage"):
        assert materials[MATERIAL_ID[name]] > 0, name
