"""The ground: gently rolling hills, roads at their height, sidewalks and lots a kerb higher, as a mesh whose
vertices near a kerb sit 1 cm either side of it (near-vertical steps along straight and curved kerbs alike).

The world frame is the LiDAR frame of the first pose; the ground within `flat_radius` of the origin is flat at
z = -mount height.
"""

from dataclasses import dataclass

import numpy as np

from mapping.simulation.geometry import smoothstep
from mapping.simulation.ground import ground_texture
from mapping.simulation.meshes import MATERIAL_ID, Mesh
from mapping.simulation.streets import CURB_HEIGHT, Place, StreetNetwork

KERB_SNAP = 0.01  # metres either side of a kerb line that its mesh vertices move to


@dataclass
class Terrain:
    """Rolling hills (a few long sinusoids, slopes of a few per cent) plus kerbs, flat near the origin."""

    network: StreetNetwork
    base: float
    directions: np.ndarray  # (K,2) unit vectors
    wavenumbers: np.ndarray  # (K,) radians per metre
    amplitudes: np.ndarray  # (K,) metres
    phases: np.ndarray  # (K,)
    flat_radius: float = 8.0

    @staticmethod
    def generate(rng: np.random.Generator, network: StreetNetwork, base: float, waves: int = 3) -> "Terrain":
        angles = rng.uniform(0, 2 * np.pi, waves)
        return Terrain(
            network,
            base,
            np.stack([np.cos(angles), np.sin(angles)], axis=1),
            2 * np.pi / rng.uniform(150, 400, waves),
            rng.uniform(0.4, 1.6, waves),
            rng.uniform(0, 2 * np.pi, waves),
        )

    def hills(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Smooth ground height (metres) without kerbs: zero within `flat_radius` of the origin."""
        x, y = np.asarray(x, dtype=np.float64), np.asarray(y, dtype=np.float64)
        along = x[..., None] * self.directions[:, 0] + y[..., None] * self.directions[:, 1]
        waves = (self.amplitudes * (np.sin(self.wavenumbers * along + self.phases) - np.sin(self.phases))).sum(axis=-1)
        window = smoothstep((np.hypot(x, y) - self.flat_radius) / 25.0)
        return self.base + window * waves

    def surface(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Ground height with kerbs: roads at `hills`, sidewalks and lots a kerb higher, lots slightly bumpy."""
        return self._height(x, y, self.network.locate(x, y))

    def _height(self, x: np.ndarray, y: np.ndarray, place: Place) -> np.ndarray:
        road, walk = place.road.reshape(np.shape(x)), place.walk.reshape(np.shape(x))
        bumps = 0.05 * np.sin(1.7 * x + 0.3) * np.sin(2.1 * y + 1.1)
        return self.hills(x, y) + np.where(road, 0.0, CURB_HEIGHT) + np.where(~road & ~walk, bumps, 0.0)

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
        """The ground as a grid mesh of `step` metres whose vertices within a step of a kerb move onto lines 1 cm
        either side of it, roughened by `ground.ground_texture` where `rng` is given; kerb faces are "curb"."""
        xs, ys = np.arange(xmin, xmax + step, step), np.arange(ymin, ymax + step, step)
        gx, gy = (a.ravel() for a in np.meshgrid(xs, ys, indexing="ij"))
        place = self.network.locate(gx, gy)
        snap = np.abs(place.kerb) < step
        outward = np.sign(place.d[snap])[:, None] * np.stack([-place.tangent[snap, 1], place.tangent[snap, 0]], 1)
        kerb = place.kerb[snap]
        move = np.where(kerb < 0, -KERB_SNAP, KERB_SNAP) - kerb
        gx[snap] += outward[:, 0] * move
        gy[snap] += outward[:, 1] * move
        place = self.network.locate(gx, gy)
        height = self._height(gx, gy, place)
        if rng is not None:
            height = height + ground_texture(rng, gx, gy, self.network.kind(place))
        vertices = np.stack([gx, gy, height], axis=-1)
        nx, ny = len(xs), len(ys)
        index = np.arange(nx * ny).reshape(nx, ny)
        a, b, c, d = index[:-1, :-1], index[1:, :-1], index[1:, 1:], index[:-1, 1:]
        triangles = np.concatenate([np.stack([a, b, c], -1).reshape(-1, 3), np.stack([a, c, d], -1).reshape(-1, 3)])
        centroid = vertices[triangles].mean(axis=1)
        kind = self.network.surface_kind(centroid[:, 0], centroid[:, 1])
        material = np.array([MATERIAL_ID["asphalt"], MATERIAL_ID["sidewalk"], MATERIAL_ID["grass"]])[kind]
        road = place.road[triangles]
        material[road.any(axis=1) & ~road.all(axis=1)] = MATERIAL_ID["curb"]
        return Mesh(vertices, triangles, material.astype(np.int32))
