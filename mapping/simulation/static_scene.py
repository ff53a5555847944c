"""Everything that never moves during a drive: rough ground, buildings with facade detail, trees, bushes,
hedges, grass verges, street lamps, signs, traffic lights, walls, fences, small clutter (`clutter`), car
parks and parked cars, near the ego's route.

Parking lanes are cut into 6 m spots. Runs of three free spots are kept for the agents that park or
leave during the drive (their middle spot), so manoeuvres never clip a parked car.
"""

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from mapping.simulation.agents import PARKED_MIX, PARKING_OFFSET, ParkingSpot, draw_kind
from mapping.simulation.clutter import clutter_item
from mapping.simulation.meshes import MATERIAL_ID, Mesh, boxes, cylinder
from mapping.simulation.shapes import bush_mesh, hedge_mesh, tree_mesh
from mapping.simulation.streets import Street, StreetGrid, Terrain
from mapping.simulation.vehicles import sample_vehicle, vehicle_mesh

SPOT_LENGTH = 6.0
NEAR_ROUTE = 130.0  # metres: objects farther from the route are left out
CAR_PARK_DEPTH, CAR_PARK_BAY, CAR_PARK_OCCUPANCY = 17.0, 2.6, 0.7  # metres, metres, share of bays taken
CLUTTER_NEAR = 70.0  # metres: small clutter farther from the route is left out
CLUTTER_SPACING = (4.0, 12.0)  # metres between clutter items along a footway


@dataclass
class StaticScene:
    mesh: Mesh
    free_spots: list[ParkingSpot]  # middle spots of reserved free runs near the route


def _frame(axis: int, along: np.ndarray, across: np.ndarray) -> np.ndarray:
    """(N,2) world xy of positions given along a street of `axis` and across it."""
    return np.stack([along, across], axis=1) if axis == 0 else np.stack([across, along], axis=1)


def _segments(grid: StreetGrid, street: Street, margin: float) -> list[tuple[float, float]]:
    """Stretches (start, end) of a street between cross streets, `margin` metres clear of each junction."""
    cross = sorted(grid.streets(1 - street.axis), key=lambda s: s.offset)
    return [
        (a.offset + a.half_width + margin, b.offset - b.half_width - margin)
        for a, b in zip(cross[:-1], cross[1:], strict=True)
        if b.offset - b.half_width - a.offset - a.half_width > 2 * margin + 5
    ]


class StaticSceneBuilder:
    def __init__(self, rng: np.random.Generator, grid: StreetGrid, terrain: Terrain, route_xy: np.ndarray) -> None:
        self.rng = rng
        self.grid = grid
        self.terrain = terrain
        self.route = cKDTree(route_xy[:: max(1, len(route_xy) // 4000)])
        self.parts: list[Mesh] = []

    def near(self, xy: np.ndarray, distance: float = NEAR_ROUTE) -> np.ndarray:
        return self.route.query(np.atleast_2d(xy))[0] < distance

    def place(self, mesh: Mesh, xy: np.ndarray, yaw: float, z: float | None = None) -> None:
        c, s = np.cos(yaw), np.sin(yaw)
        ground = self.terrain.surface(np.array(xy[0]), np.array(xy[1])) if z is None else z
        self.parts.append(mesh.transformed(np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]), [xy[0], xy[1], float(ground)]))

    def build(self, bounds: tuple[float, float, float, float]) -> StaticScene:
        self.parts.append(self.terrain.mesh(*bounds, rng=self.rng))
        free = []
        for street in self.grid.x_streets + self.grid.y_streets:
            for start, end in _segments(self.grid, street, 0.0):
                for side in (-1.0, 1.0):
                    self._street_side(street, start, end, side)
                    self._clutter(street, start, end, side)
                    if street.parking:
                        free += self._parking(street, start + 8.0, end - 8.0, side)
            self._junction_furniture(street)
        self._blocks()
        return StaticScene(Mesh.concatenate(self.parts), free)

    def _street_side(self, street: Street, start: float, end: float, side: float) -> None:
        """Trees, lamps and signs on the curb side of a sidewalk, away from the junction corners; along a grass
        verge, a regular row of trees in it."""
        across = street.offset + side * (street.half_road + (street.verge / 2 if street.verge else 0.6))
        facing = (0.0 if street.axis == 0 else np.pi / 2) + (np.pi / 2 if side < 0 else -np.pi / 2)
        tree_share, spacing = (0.75, (7.0, 11.0)) if street.verge else (0.45, (7.0, 16.0))
        position = start + 6.0 + self.rng.uniform(0, 6)
        while position < end - 6.0:
            xy = _frame(street.axis, np.array([position]), np.array([across]))[0]
            if self.near(xy)[0]:
                roll = self.rng.random()
                if roll < tree_share:
                    self.place(tree_mesh(self.rng, self.rng.uniform(5, 10), self.rng.uniform(1.5, 3.0)), xy, 0.0)
                elif roll < tree_share + 0.2:
                    self.place(_street_lamp(), xy, facing)
                elif roll < tree_share + 0.3:
                    self.place(_sign(self.rng), xy, facing)
                elif roll < tree_share + 0.4:
                    self.place(bush_mesh(self.rng, self.rng.uniform(0.35, 0.6)), xy, 0.0)
            position += self.rng.uniform(*spacing)

    def _clutter(self, street: Street, start: float, end: float, side: float) -> None:
        """Bins, bollards, bicycles, benches and the like every few metres on the footway, at its kerb side or
        against the buildings, near the route."""
        kerb = street.half_road + street.verge + 0.45
        position = start + self.rng.uniform(1, 6)
        while position < end - 2.0:
            across = street.offset + side * (kerb if self.rng.random() < 0.6 else street.half_width - 0.5)
            xy = _frame(street.axis, np.array([position]), np.array([across]))[0]
            if self.near(xy, CLUTTER_NEAR)[0]:
                self.place(clutter_item(self.rng), xy, (0.0 if street.axis == 0 else np.pi / 2))
            position += self.rng.uniform(*CLUTTER_SPACING)

    def _parking(self, street: Street, start: float, end: float, side: float) -> list[ParkingSpot]:
        """Fill a parking lane with parked cars; returns the spots kept free for parking agents."""
        count = int((end - start) // SPOT_LENGTH)
        centres = start + SPOT_LENGTH * (np.arange(count) + 0.5)
        across = street.offset + side * PARKING_OFFSET
        xy = _frame(street.axis, centres, np.full(count, across))
        direction = np.zeros(2)
        direction[street.axis] = -side if street.axis == 0 else side
        reserved = np.zeros(count, dtype=bool)
        free = []
        near = self.near(xy, 60.0)
        k = 1
        while k < count - 1:
            if near[k] and self.rng.random() < 0.12:
                reserved[k - 1 : k + 2] = True
                free.append(ParkingSpot(xy[k], direction.copy(), street.axis))
                k += 4
            else:
                k += 1
        heading = float(np.arctan2(direction[1], direction[0]))
        for k in range(count):
            if reserved[k] or not self.near(xy[k])[0] or self.rng.random() > 0.6:
                continue
            jitter = self.rng.uniform(-0.4, 0.4) * np.array([np.cos(heading), np.sin(heading)])
            self.place(
                vehicle_mesh(sample_vehicle(self.rng, draw_kind(self.rng, PARKED_MIX))),
                xy[k] + jitter,
                heading + self.rng.normal(0, 0.03),
                self.terrain.hills(*xy[k]),
            )
        return free

    def _junction_furniture(self, street: Street) -> None:
        """Traffic lights on the corners where this street meets the cross streets."""
        for cross in self.grid.streets(1 - street.axis):
            for a in (-1, 1):
                for b in (-1, 1):
                    along = cross.offset + a * (cross.half_road + 0.5)
                    across = street.offset + b * (street.half_road + 0.5)
                    xy = _frame(street.axis, np.array([along]), np.array([across]))[0]
                    if self.near(xy, 90.0)[0] and self.rng.random() < 0.35:
                        self.place(_traffic_light(), xy, float(self.rng.uniform(0, 2 * np.pi)))

    def _blocks(self) -> None:
        """Buildings along the edges of each block, gaps closed by walls, fences or hedges."""
        for low_y, high_y in zip(self.grid.x_streets[:-1], self.grid.x_streets[1:], strict=True):
            for low_x, high_x in zip(self.grid.y_streets[:-1], self.grid.y_streets[1:], strict=True):
                x0, x1 = low_x.offset + low_x.half_width, high_x.offset - high_x.half_width
                y0, y1 = low_y.offset + low_y.half_width, high_y.offset - high_y.half_width
                if x1 - x0 < 20 or y1 - y0 < 20:
                    continue
                style = {
                    "height": self.rng.uniform(6, 22),
                    "setback": self.rng.uniform(0, 3),
                    "light": self.rng.random() < 0.5,
                    "hedges": self.rng.random() < 0.6,
                }
                edges = [
                    (np.array([x0, y0]), np.array([1.0, 0.0]), x1 - x0),
                    (np.array([x1, y1]), np.array([-1.0, 0.0]), x1 - x0),
                    (np.array([x1, y0]), np.array([0.0, 1.0]), y1 - y0),
                    (np.array([x0, y1]), np.array([0.0, -1.0]), y1 - y0),
                ]
                for origin, along, length in edges:
                    self._frontage(origin, along, length, style)

    def _frontage(self, origin: np.ndarray, along: np.ndarray, length: float, style: dict) -> None:
        """Buildings (behind a hedge where set back), gap fillers and car parks along one block edge, which
        starts at `origin` (the back of the sidewalk) and runs `length` metres along the unit `along`."""
        inward = np.array([-along[1], along[0]])
        yaw = float(np.arctan2(along[1], along[0]))
        position = self.rng.uniform(0, 4)
        while position < length - 6:
            roll = self.rng.random()
            car_park = roll >= 0.9 and length - position > 20
            width = min(self.rng.uniform(20, 45) if car_park else self.rng.uniform(8, 25), length - position)
            edge = origin + along * (position + width / 2)
            front = edge + inward * style["setback"]
            if self.near(front)[0]:
                if car_park:
                    self._car_park(edge, along, inward, width)
                elif roll < 0.76:
                    depth = self.rng.uniform(9, 16)
                    height = float(np.clip(style["height"] * self.rng.uniform(0.7, 1.3), 4, 30))
                    self._building(front, along, inward, width, depth, height, style["light"])
                    if style["setback"] > 1.3 and style["hedges"]:
                        self.place(hedge_mesh(self.rng, width - 0.6), edge + inward * 0.6, yaw)
                else:
                    self._gap_filler(front, along, width)
            position += width + (self.rng.uniform(2, 6) if self.rng.random() < 0.3 else 0.0)

    def _car_park(self, edge: np.ndarray, along: np.ndarray, inward: np.ndarray, width: float) -> None:
        """An asphalt lot `width` metres along the street, `CAR_PARK_DEPTH` deep from `edge` (the middle of its
        street side), with two rows of cars parked nose-in or reversed in, drawn from the parked-car family."""
        yaw = float(np.arctan2(along[1], along[0]))
        corners = edge + np.array(
            [s * along * width / 2 + d * inward * CAR_PARK_DEPTH for s in (-1, 1) for d in (0, 1)]
        )
        heights = self.terrain.surface(corners[:, 0], corners[:, 1])
        top = float(heights.max()) + 0.03
        bottom = float(heights.min()) - 0.3
        centre = edge + inward * CAR_PARK_DEPTH / 2
        self.parts.append(
            boxes([[*centre, (top + bottom) / 2]], [[width, CAR_PARK_DEPTH, top - bottom]], yaw, "asphalt")
        )
        bays = int((width - 1.0) // CAR_PARK_BAY)
        for row in (3.0, CAR_PARK_DEPTH - 3.0):
            for k in range(bays):
                if self.rng.random() > CAR_PARK_OCCUPANCY:
                    continue
                u = (k - (bays - 1) / 2) * CAR_PARK_BAY + self.rng.uniform(-0.2, 0.2)
                heading = yaw + np.pi / 2 + np.pi * (self.rng.random() < 0.5) + self.rng.normal(0, 0.04)
                body = sample_vehicle(self.rng, draw_kind(self.rng, PARKED_MIX | {"truck": 0.0}))
                self.place(vehicle_mesh(body), edge + along * u + inward * row, heading, top)

    def _building(
        self,
        front: np.ndarray,
        along: np.ndarray,
        inward: np.ndarray,
        width: float,
        depth: float,
        height: float,
        light: bool,
    ) -> None:
        corners = front + np.array([s * along * width / 2 + d * inward * depth for s in (-1, 1) for d in (0, 1)])
        base = float(self.terrain.surface(corners[:, 0], corners[:, 1]).min()) - 0.3
        yaw = float(np.arctan2(along[1], along[0]))
        material = "facade_light" if light else "facade"
        centre = front + inward * depth / 2
        parts = [boxes([[*centre, base + (height + 0.3) / 2]], [[width, depth, height + 0.3]], yaw, material)]
        parts.append(_facade(self.rng, front, along, -inward, width, base + 0.3, height))
        self.parts.extend(parts)

    def _gap_filler(self, front: np.ndarray, along: np.ndarray, width: float) -> None:
        """A wall, a fence or a hedge (set back into the lot, clear of the sidewalk) across a gap between buildings."""
        yaw = float(np.arctan2(along[1], along[0]))
        inward = np.array([-along[1], along[0]])
        ground = float(self.terrain.surface(np.array(front[0]), np.array(front[1])))
        roll = self.rng.random()
        if roll < 0.4:
            height = self.rng.uniform(1.2, 2.5)
            self.parts.append(
                boxes([[*front, ground + height / 2 - 0.1]], [[width, 0.3, height + 0.2]], yaw, "concrete")
            )
        elif roll < 0.75:
            self.parts.append(_fence(front, along, width, ground))
        else:
            self.place(hedge_mesh(self.rng, width - 0.4), front + inward * 1.7, yaw)


def _facade(
    rng: np.random.Generator,
    front: np.ndarray,
    along: np.ndarray,
    outward: np.ndarray,
    width: float,
    base: float,
    height: float,
) -> Mesh:
    """Street-side facade relief: floor bands, window panes with sills, pilasters, balconies, a cornice."""
    yaw = float(np.arctan2(along[1], along[0]))
    centres, sizes, materials = [], [], []

    def add(u: float, z: float, size: tuple[float, float, float], protrusion: float, material: str) -> None:
        centres.append([*(front + along * u + outward * (protrusion - size[1] / 2)), z])
        sizes.append(size)
        materials.append(MATERIAL_ID[material])

    floors = max(1, int((height - 1.0) // 3.2))
    bay = rng.uniform(2.4, 3.4)
    bays = max(1, int(width // bay))
    bay_centres = (np.arange(bays) - (bays - 1) / 2) * (width / bays)
    balconies = rng.random() < 0.35
    add(0.0, base + height + 0.25, (width + 0.4, 0.6, 0.5), 0.4, "concrete")
    for floor in range(floors):
        z0 = base + floor * 3.2
        add(0.0, z0 + 3.1, (width, 0.3, 0.2), 0.12, "concrete")
        for u in bay_centres:
            if floor == 0:
                add(u, z0 + 1.5, (width / bays * 0.8, 0.06, 2.4), 0.02, "window")
                continue
            add(u, z0 + 1.7, (1.2, 0.06, 1.5), 0.02, "window")
            add(u, z0 + 0.9, (1.4, 0.25, 0.1), 0.15, "concrete")
            if balconies and floor % 2 == 1:
                add(u, z0 + 0.15, (2.0, 1.1, 0.15), 1.1, "concrete")
                add(u, z0 + 0.75, (2.0, 0.06, 1.0), 1.1, "metal")
        for u in (bay_centres[:-1] + bay_centres[1:]) / 2:
            add(u, z0 + 1.6, (0.35, 0.18, 3.2), 0.18, "facade")
    return boxes(np.array(centres), np.array(sizes), yaw, np.array(materials))


def _street_lamp() -> Mesh:
    """A 7 m pole with an arm reaching over the road (+x) and a lamp head."""
    pole = cylinder(0.09, 7.0, 8, "metal")
    arm = boxes([[0.8, 0, 6.9]], [[1.6, 0.08, 0.08]], 0.0, "metal")
    head = boxes([[1.55, 0, 6.8]], [[0.6, 0.25, 0.15]], 0.0, "metal")
    return Mesh.concatenate([pole, arm, head])


def _sign(rng: np.random.Generator) -> Mesh:
    """A 2.6 m post with a plate facing the road."""
    pole = cylinder(0.04, 2.6, 6, "metal")
    size = rng.uniform(0.5, 0.8)
    plate = boxes([[0.05, 0, 2.6 - size / 2]], [[0.03, size, size]], 0.0, "sign")
    return Mesh.concatenate([pole, plate])


def _traffic_light() -> Mesh:
    pole = cylinder(0.07, 3.4, 8, "metal")
    head = boxes([[0, 0, 3.0]], [[0.3, 0.3, 0.9]], 0.0, "metal")
    return Mesh.concatenate([pole, head])


def _fence(front: np.ndarray, along: np.ndarray, width: float, ground: float) -> Mesh:
    """Posts every 2 m and two rails, 1.3 m high."""
    yaw = float(np.arctan2(along[1], along[0]))
    posts = np.arange(-width / 2, width / 2 + 0.01, 2.0)
    centres = [[*(front + along * u), ground + 0.6] for u in posts]
    sizes = [[0.08, 0.08, 1.4]] * len(posts)
    centres += [[*front, ground + z] for z in (0.45, 1.15)]
    sizes += [[width, 0.05, 0.1]] * 2
    return boxes(np.array(centres), np.array(sizes), yaw, "wood")
