"""The street grid and the ground: roads with curbs, sidewalks, lots, on gently rolling terrain.

Streets are straight and axis-aligned: `Street(axis=0, offset=Y)` runs along x at y = Y, `axis=1` runs
along y at x = X. Each has two 3.5 m lanes, optional 2.3 m parking lanes, a 15 cm curb and a sidewalk.
The world frame is the LiDAR frame of the first pose: the ego starts at the origin heading +x in the
right lane of the street at y = 1.75, and the ground there is flat at z = -mount height.
"""

from dataclasses import dataclass

import numpy as np

from mapping.simulation.geometry import smoothstep
from mapping.simulation.ground import GRASS, ROAD, WALK, ground_texture
from mapping.simulation.meshes import MATERIAL_ID, Mesh

LANE_WIDTH = 3.5
PARKING_WIDTH = 2.3
CURB_HEIGHT = 0.15
EGO_STREET_OFFSET = LANE_WIDTH / 2
VERGE_SHARE = 0.35  # streets with a grass verge (and trees along it)


@dataclass(frozen=True)
class Street:
    """One straight street; `offset` is its centre line's y (axis 0) or x (axis 1) in metres."""

    axis: int
    offset: float
    parking: bool
    sidewalk: float
    verge: float = 0.0  # metres of grass between the kerb and the footway (part of the sidewalk width)

    @property
    def half_road(self) -> float:
        """Centre line to curb, metres."""
        return LANE_WIDTH + (PARKING_WIDTH if self.parking else 0.4)

    @property
    def half_width(self) -> float:
        """Centre line to the back of the sidewalk, metres."""
        return self.half_road + self.sidewalk


@dataclass
class StreetGrid:
    """Streets along x (`x_streets`, sorted by y) and along y (`y_streets`, sorted by x)."""

    x_streets: list[Street]
    y_streets: list[Street]

    @staticmethod
    def generate(rng: np.random.Generator, extent: float) -> "StreetGrid":
        """A grid reaching `extent` metres from the origin in every direction, ego street at y = 1.75."""

        def offsets(first: float) -> list[float]:
            forward, backward = [first], [first - rng.uniform(70, 130)]
            while forward[-1] < extent:
                forward.append(forward[-1] + rng.uniform(70, 130))
            while backward[-1] > -extent:
                backward.append(backward[-1] - rng.uniform(70, 130))
            return sorted(backward + forward)

        def street(axis: int, offset: float) -> Street:
            sidewalk = float(rng.uniform(3.0, 4.5))
            verge = float(rng.uniform(1.2, 0.45 * sidewalk)) if rng.random() < VERGE_SHARE else 0.0
            return Street(axis, offset, bool(rng.random() < 0.75), sidewalk, verge)

        x_offsets = offsets(EGO_STREET_OFFSET)
        y_offsets = offsets(float(rng.uniform(45, 90)))
        x_streets = [street(0, y) for y in x_offsets]
        ego = x_offsets.index(EGO_STREET_OFFSET)
        x_streets[ego] = Street(0, EGO_STREET_OFFSET, True, x_streets[ego].sidewalk, x_streets[ego].verge)
        return StreetGrid(x_streets, [street(1, x) for x in y_offsets])

    def streets(self, axis: int) -> list[Street]:
        return self.x_streets if axis == 0 else self.y_streets

    def on_marking(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Boolean mask of road points on painted lines: the dashed centre line (3 m on, 3 m off, 12 cm wide)
        and the solid lines at the parking lanes' edge, outside junctions."""
        x, y = np.asarray(x, dtype=np.float64), np.asarray(y, dtype=np.float64)
        marked = np.zeros(x.shape, dtype=bool)
        for axis, across, along in ((0, y, x), (1, x, y)):
            street = self._nearest(axis, across)
            offset = np.abs(across - np.array([s.offset for s in self.streets(axis)])[street])
            parking = np.array([s.parking for s in self.streets(axis)])[street]
            cross = self._nearest(1 - axis, along)
            cross_offsets = np.array([s.offset for s in self.streets(1 - axis)])
            cross_widths = np.array([s.half_width for s in self.streets(1 - axis)])
            outside_junction = np.abs(along - cross_offsets[cross]) > cross_widths[cross]
            dashed = (offset < 0.06) & (np.mod(along, 6.0) < 3.0)
            edge = parking & (np.abs(offset - LANE_WIDTH) < 0.06)
            marked |= (dashed | edge) & outside_junction
        return marked

    def _nearest(self, axis: int, coordinate: np.ndarray) -> np.ndarray:
        """Index of the street of `axis` whose centre line is nearest each coordinate (streets are sorted)."""
        offsets = np.array([s.offset for s in self.streets(axis)])
        right = np.clip(np.searchsorted(offsets, coordinate), 1, len(offsets) - 1)
        return np.where(
            np.abs(coordinate - offsets[right - 1]) <= np.abs(coordinate - offsets[right]), right - 1, right
        )

    def classify(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Boolean masks (road, sidewalk) for points (x, y)."""
        road = np.zeros(np.shape(x), dtype=bool)
        walk = np.zeros(np.shape(x), dtype=bool)
        for streets, coordinate in ((self.x_streets, y), (self.y_streets, x)):
            for street in streets:
                distance = np.abs(coordinate - street.offset)
                road |= distance < street.half_road
                walk |= distance < street.half_width
        return road, walk & ~road

    def surface_kind(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """`ground.ROAD`, `ground.WALK` or `ground.GRASS` (lots and verges) for points (x, y)."""
        road, walk = self.classify(x, y)
        verge = np.zeros(np.shape(x), dtype=bool)
        for streets, coordinate in ((self.x_streets, y), (self.y_streets, x)):
            for street in streets:
                distance = np.abs(coordinate - street.offset)
                verge |= (distance >= street.half_road) & (distance < street.half_road + street.verge)
        return np.where(road, ROAD, np.where(walk & ~verge, WALK, GRASS))


@dataclass
class Terrain:
    """Rolling hills (a few long sinusoids, slopes of a few per cent) plus curbs, flat near the origin."""

    grid: StreetGrid
    base: float
    directions: np.ndarray  # (K,2) unit vectors
    wavenumbers: np.ndarray  # (K,) radians per metre
    amplitudes: np.ndarray  # (K,) metres
    phases: np.ndarray  # (K,)
    flat_radius: float = 8.0

    @staticmethod
    def generate(rng: np.random.Generator, grid: StreetGrid, base: float, waves: int = 3) -> "Terrain":
        angles = rng.uniform(0, 2 * np.pi, waves)
        return Terrain(
            grid,
            base,
            np.stack([np.cos(angles), np.sin(angles)], axis=1),
            2 * np.pi / rng.uniform(150, 400, waves),
            rng.uniform(0.4, 1.6, waves),
            rng.uniform(0, 2 * np.pi, waves),
        )

    def hills(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Smooth ground height (metres) without curbs: zero within `flat_radius` of the origin."""
        x, y = np.asarray(x, dtype=np.float64), np.asarray(y, dtype=np.float64)
        along = x[..., None] * self.directions[:, 0] + y[..., None] * self.directions[:, 1]
        waves = (self.amplitudes * (np.sin(self.wavenumbers * along + self.phases) - np.sin(self.phases))).sum(axis=-1)
        window = smoothstep((np.hypot(x, y) - self.flat_radius) / 25.0)
        return self.base + window * waves

    def surface(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Ground height with curbs: roads at `hills`, sidewalks and lots a curb higher, lots slightly bumpy."""
        road, walk = self.grid.classify(x, y)
        lot = ~road & ~walk
        bumps = 0.05 * np.sin(1.7 * x + 0.3) * np.sin(2.1 * y + 1.1)
        return self.hills(x, y) + np.where(road, 0.0, CURB_HEIGHT) + np.where(lot, bumps, 0.0)

    def slope_angles(
        self, x: np.ndarray, y: np.ndarray, heading: np.ndarray, half_base: float = 1.2
    ) -> tuple[np.ndarray, np.ndarray]:
        """(pitch, roll) radians of a body of half wheelbase `half_base` metres resting on the hills."""
        c, s = np.cos(heading), np.sin(heading)
        front = self.hills(x + half_base * c, y + half_base * s) - self.hills(x - half_base * c, y - half_base * s)
        left = self.hills(x - half_base * s, y + half_base * c) - self.hills(x + half_base * s, y - half_base * c)
        return -np.arctan2(front, 2 * half_base), np.arctan2(left, 2 * half_base)

    def mesh(
        self,
        xmin: float,
        xmax: float,
        ymin: float,
        ymax: float,
        rng: np.random.Generator | None = None,
        step: float = 1.0,
    ) -> Mesh:
        """The ground as a grid mesh with extra grid lines 2 cm either side of every curb (near-vertical steps),
        roughened by `ground.ground_texture` where `rng` is given."""

        def lines(low: float, high: float, streets: list[Street]) -> np.ndarray:
            regular = np.arange(low, high + step, step)
            curbs = [
                street.offset + sign * street.half_road + eps
                for street in streets
                for sign in (-1, 1)
                for eps in (-0.01, 0.01)
            ]
            curbs = [c for c in curbs if low < c < high]
            return np.unique(np.concatenate([regular, curbs]))

        xs = lines(xmin, xmax, self.grid.y_streets)
        ys = lines(ymin, ymax, self.grid.x_streets)
        gx, gy = np.meshgrid(xs, ys, indexing="ij")
        height = self.surface(gx, gy)
        if rng is not None:
            height = height + ground_texture(rng, gx, gy, self.grid.surface_kind(gx, gy))
        vertices = np.stack([gx, gy, height], axis=-1).reshape(-1, 3)
        nx, ny = len(xs), len(ys)
        index = np.arange(nx * ny).reshape(nx, ny)
        a, b, c, d = index[:-1, :-1], index[1:, :-1], index[1:, 1:], index[:-1, 1:]
        triangles = np.concatenate([np.stack([a, b, c], -1).reshape(-1, 3), np.stack([a, c, d], -1).reshape(-1, 3)])
        cx = ((xs[:-1] + xs[1:]) / 2)[:, None] * np.ones(ny - 1)
        cy = np.ones(nx - 1)[:, None] * ((ys[:-1] + ys[1:]) / 2)
        kind = self.grid.surface_kind(cx, cy)
        material = np.array([MATERIAL_ID["asphalt"], MATERIAL_ID["sidewalk"], MATERIAL_ID["grass"]])[kind].reshape(-1)
        return Mesh(vertices, triangles, np.concatenate([material, material]).astype(np.int32))
