"""Everything that never moves during a drive: rough ground, buildings with facade detail, trees, bushes,
hedges, grass verges, street lamps, signs, traffic lights, walls, fences, small clutter (`clutter`), car
parks and parked cars, near the ego's route, laid out along each street (straight or curved) between the
mouths of its junctions.

Parking lanes are cut into 6 m spots. Runs of three free spots are kept for the agents that park or
leave during the drive (their middle spot), so manoeuvres never clip a parked car. Buildings, car parks and
the walls between them stand behind the sidewalks: one that would reach a road or sidewalk of any street,
or into a building placed before, is left out (or built half as wide).
"""

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from mapping.simulation.agents import PARKED_MIX, ParkingSpot, draw_kind
from mapping.simulation.clutter import clutter_item
from mapping.simulation.meshes import MATERIAL_ID, Mesh, boxes, cylinder
from mapping.simulation.shapes import bush_mesh, hedge_mesh, tree_mesh
from mapping.simulation.streets import LANE_WIDTH, Junction, Street, StreetNetwork
from mapping.simulation.terrain import Terrain
from mapping.simulation.vehicles import sample_vehicle, vehicle_mesh

SPOT_LENGTH = 6.0
NEAR_ROUTE = 130.0  # metres: objects farther from the route are left out
CAR_PARK_DEPTH, CAR_PARK_BAY, CAR_PARK_OCCUPANCY = 17.0, 2.6, 0.7  # metres, metres, share of bays taken
CLUTTER_NEAR = 70.0  # metres: small clutter farther from the route is left out
CLUTTER_SPACING = (4.0, 12.0)  # metres between clutter items along a footway
LOT_CLEARANCE = 0.2  # metres a footprint keeps behind the back of every sidewalk
FOOTPRINT_STEP = 2.0  # metres between the points a footprint is checked at


@dataclass
class StaticScene:
    mesh: Mesh
    free_spots: list[ParkingSpot]  # middle spots of reserved free runs near the route


class StaticSceneBuilder:
    def __init__(
        self, rng: np.random.Generator, network: StreetNetwork, terrain: Terrain, route_xy: np.ndarray
    ) -> None:
        self.rng = rng
        self.network = network
        self.terrain = terrain
        self.route = cKDTree(route_xy[:: max(1, len(route_xy) // 4000)])
        self.parts: list[Mesh] = []
        self.footprints: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []  # (corner, along * width, inward * depth)

    def near(self, xy: np.ndarray, distance: float = NEAR_ROUTE) -> np.ndarray:
        return self.route.query(np.atleast_2d(xy))[0] < distance

    def place(self, mesh: Mesh, xy: np.ndarray, yaw: float, z: float | None = None) -> None:
        c, s = np.cos(yaw), np.sin(yaw)
        ground = self.terrain.surface(np.array(xy[0]), np.array(xy[1])) if z is None else z
        self.parts.append(mesh.transformed(np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]), [xy[0], xy[1], float(ground)]))

    def build(self, bounds: tuple[float, float, float, float]) -> StaticScene:
        self.parts.append(self.terrain.mesh(*bounds, rng=self.rng))
        free = []
        stretches = [(k, street, *span) for k, street in enumerate(self.network.streets) for span in self._stretches(k)]
        for index, street, start, end in stretches:
            for side in (-1.0, 1.0):
                self._street_side(street, start, end, side)
                self._clutter(street, start, end, side)
                if street.parking:
                    free += self._parking(index, start + 8.0, end - 8.0, side)
        for junction in self.network.junctions:
            self._traffic_lights(junction)
        for _, street, start, end in stretches:
            for side in (-1.0, 1.0):
                self._frontage(street, start, end, side)
        return StaticScene(Mesh.concatenate(self.parts), free)

    def _stretches(self, index: int) -> list[tuple[float, float]]:
        """(start, end) arc lengths of the stretches of street `index` between its junctions' mouths (where the
        other street's half width crosses this one's) that come within `NEAR_ROUTE` of the route."""
        street = self.network.streets[index]
        samples = np.arange(0.0, street.length, 2.0)
        near = self.near(street.point(samples, np.zeros(len(samples))), NEAR_ROUTE + street.half_width)
        if not near.any():
            return []
        low, high = samples[near][0], samples[near][-1] + 2.0
        edges = [0.0]
        for s, junction in self.network.junctions_of(index):
            other = self.network.streets[junction.other(index)[0]]
            sine = max(self.network.crossing_sine(junction), 0.3)
            half = (other.half_width + street.half_width * np.sqrt(1 - sine**2)) / sine
            edges += [s - half, s + half]
        edges.append(street.length)
        return [
            (max(a, low), min(b, high))
            for a, b in zip(edges[::2], edges[1::2], strict=True)
            if min(b, high) - max(a, low) > 5.0
        ]

    def _street_side(self, street: Street, start: float, end: float, side: float) -> None:
        """Trees, lamps and signs on the kerb side of a sidewalk, away from the junction corners; along a grass
        verge, a regular row of trees in it."""
        across = side * (street.half_road + (street.verge / 2 if street.verge else 0.6))
        tree_share, spacing = (0.75, (7.0, 11.0)) if street.verge else (0.45, (7.0, 16.0))
        position = start + 6.0 + self.rng.uniform(0, 6)
        while position < end - 6.0:
            xy = street.point(np.array([position]), np.array([across]))[0]
            if self.near(xy)[0]:
                facing = float(street.heading(np.array([position]))[0]) - side * np.pi / 2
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
            across = side * (kerb if self.rng.random() < 0.6 else street.half_width - 0.5)
            xy = street.point(np.array([position]), np.array([across]))[0]
            if self.near(xy, CLUTTER_NEAR)[0]:
                self.place(clutter_item(self.rng), xy, float(street.heading(np.array([position]))[0]))
            position += self.rng.uniform(*CLUTTER_SPACING)

    def _parking(self, index: int, start: float, end: float, side: float) -> list[ParkingSpot]:
        """Fill a parking lane of street `index` with parked cars; returns the spots kept free for parking agents."""
        street = self.network.streets[index]
        count = int((end - start) // SPOT_LENGTH)
        if count < 1:
            return []
        centres = start + SPOT_LENGTH * (np.arange(count) + 0.5)
        xy = street.point(centres, np.full(count, side * street.parking_offset))
        heading = street.heading(centres) + (np.pi if side > 0 else 0.0)  # the lanes left of the centre run back
        direction = np.stack([np.cos(heading), np.sin(heading)], axis=1)
        reserved = np.zeros(count, dtype=bool)
        free = []
        near = self.near(xy, 60.0)
        k = 1
        while k < count - 1:
            if near[k] and self.rng.random() < 0.12:
                reserved[k - 1 : k + 2] = True
                free.append(ParkingSpot(xy[k], direction[k], index, float(centres[k]), side))
                k += 4
            else:
                k += 1
        for k in range(count):
            if reserved[k] or not self.near(xy[k])[0] or self.rng.random() > 0.6:
                continue
            centre = xy[k] + self.rng.uniform(-0.4, 0.4) * direction[k]
            body = sample_vehicle(self.rng, draw_kind(self.rng, PARKED_MIX))
            yaw = heading[k] + self.rng.normal(0, 0.03)
            if self._clear_of_lanes(street, centre, yaw, body.length, body.width):
                self.place(vehicle_mesh(body), centre, yaw, self.terrain.hills(*xy[k]))
        return free

    def _clear_of_lanes(self, street: Street, centre: np.ndarray, yaw: float, length: float, width: float) -> bool:
        """Whether a box `length` x `width` metres at `centre` turned by `yaw` stays out of `street`'s lanes (a wide
        truck, or a long one on a bend, would reach into them)."""
        corners = np.array([[a * length / 2, b * width / 2] for a in (-1, 1) for b in (-1, 1)])
        c, s = np.cos(yaw), np.sin(yaw)
        xy = centre + corners @ np.array([[c, s], [-s, c]])
        return bool((np.abs(street.project(xy)[1]) >= street.lanes * LANE_WIDTH).all())

    def _traffic_lights(self, junction: Junction) -> None:
        """Traffic lights on the corners of a junction, half a metre behind both kerbs."""
        a, b = (self.network.streets[k] for k in junction.streets)
        normals = np.array(
            [
                [-np.sin(h), np.cos(h)]
                for h in (a.heading(np.array([junction.s[0]]))[0], b.heading(np.array([junction.s[1]]))[0])
            ]
        )
        for sign_a in (-1, 1):
            for sign_b in (-1, 1):
                offsets = np.array([sign_a * (a.half_road + 0.5), sign_b * (b.half_road + 0.5)])
                xy = junction.centre + np.linalg.solve(normals, offsets)
                if self.near(xy, 90.0)[0] and self.network.locate(*xy[:, None]).walk[0] and self.rng.random() < 0.35:
                    self.place(_traffic_light(), xy, float(self.rng.uniform(0, 2 * np.pi)))

    def _frontage(self, street: Street, start: float, end: float, side: float) -> None:
        """Buildings (behind a hedge where set back), gap fillers and car parks along one side of a stretch, facing
        the street from behind its sidewalk."""
        style = {
            "height": self.rng.uniform(6, 22),
            "setback": self.rng.uniform(0, 3),
            "light": self.rng.random() < 0.5,
            "hedges": self.rng.random() < 0.6,
        }
        position = start + self.rng.uniform(0, 4)
        while position < end - 6:
            roll = self.rng.random()
            car_park = roll >= 0.9 and end - position > 20
            width = min(self.rng.uniform(20, 45) if car_park else self.rng.uniform(8, 25), end - position)
            middle = position + width / 2
            heading = float(street.heading(np.array([middle]))[0])
            along = side * np.array([np.cos(heading), np.sin(heading)])
            inward = np.array([-along[1], along[0]])  # away from the street
            edge = street.point(np.array([middle]), np.array([side * street.half_width]))[0]
            front = edge + inward * style["setback"]
            yaw = float(np.arctan2(along[1], along[0]))
            if self.near(front)[0]:
                if car_park:
                    if self._claim(edge, along, inward, width, CAR_PARK_DEPTH):
                        self._car_park(edge, along, inward, width)
                elif roll < 0.76:
                    depth = self.rng.uniform(9, 16)
                    height = float(np.clip(style["height"] * self.rng.uniform(0.7, 1.3), 4, 30))
                    for built in (width, width / 2):
                        if self._claim(edge, along, inward, built, style["setback"] + depth):
                            self._building(front, along, inward, built, depth, height, style["light"])
                            if style["setback"] > 1.3 and style["hedges"]:
                                self.place(hedge_mesh(self.rng, built - 0.6), edge + inward * 0.6, yaw)
                            break
                elif self._claim(front, along, inward, width, 0.3):
                    self._gap_filler(front, along, width)
            position += width + (self.rng.uniform(2, 6) if self.rng.random() < 0.3 else 0.0)

    def _claim(self, edge: np.ndarray, along: np.ndarray, inward: np.ndarray, width: float, depth: float) -> bool:
        """Reserve the footprint `width` metres along `along` (centred on `edge`) and `depth` metres `inward` from
        it, unless any of it lies on a road or sidewalk (within `LOT_CLEARANCE`) or in a footprint reserved before."""
        u = np.linspace(-width / 2, width / 2, max(2, int(np.ceil(width / FOOTPRINT_STEP)) + 1))
        v = np.linspace(
            LOT_CLEARANCE + 0.1, max(depth, LOT_CLEARANCE + 0.1), max(2, int(np.ceil(depth / FOOTPRINT_STEP)) + 1)
        )
        points = edge + u[:, None, None] * along + v[None, :, None] * inward
        points = points.reshape(-1, 2)
        if (self.network.locate(points[:, 0], points[:, 1]).back < LOT_CLEARANCE).any():
            return False
        corner = edge - along * width / 2
        for other_corner, other_along, other_inward in self.footprints:
            local = points - other_corner
            a = local @ other_along / (other_along @ other_along)
            b = local @ other_inward / (other_inward @ other_inward)
            if ((a > 0) & (a < 1) & (b > 0) & (b < 1)).any():
                return False
        self.footprints.append((corner, along * width, inward * depth))
        return True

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
