"""Triangle meshes built from primitives (boxes, cylinders, blobs), each triangle tagged with a material.

Everything is plain numpy: vertices (V,3) float64 metres, triangles (T,3) int64, materials (T,) int32.
Materials index `MATERIALS`, whose reflectivity (albedo at 905 nm) drives the simulated intensity and
dropout; `SPECULAR`, `TRANSMISSION`, `POROUS` and `RETROREFLECTIVE` name the materials that return light
otherwise (see `mapping.simulation.optics`).
"""

import functools
from dataclasses import dataclass, field

import numpy as np

from mapping.simulation.geometry import rotation_matrices

MATERIALS = {
    "asphalt": 0.12,
    "sidewalk": 0.30,
    "curb": 0.35,
    "grass": 0.45,
    "facade": 0.35,
    "facade_light": 0.60,
    "glass": 0.05,
    "window": 0.05,
    "roof": 0.25,
    "wood": 0.30,
    "foliage": 0.55,
    "bark": 0.25,
    "metal": 0.40,
    "sign": 0.95,
    "concrete": 0.40,
    "paint": 0.50,
    "paint_dark": 0.03,
    "ego_paint": 0.03,
    "paint_mid": 0.18,
    "plate": 0.90,
    "marking": 0.70,
    "tyre": 0.06,
    "skin": 0.40,
    "cloth": 0.30,
    "plastic": 0.25,
}
SPECULAR = (
    "glass",
    "window",
    "metal",
    "paint",
    "paint_dark",
    "paint_mid",
)  # return falls off fast away from normal incidence
TRANSMISSION = {"glass": 0.85, "window": 0.15, "ego_paint": 0.99}  # share of rays that return nothing: they pass
# through vehicle glass or windows in front of a building's mass, or are mirrored away by the carrier car's own
# roof and bonnet, which the sensor sees from just above at grazing angles
POROUS = {"foliage": 0.5}  # mean depth (metres) a ray travels into the volume before a leaf returns it
RETROREFLECTIVE = ("sign", "plate")  # return light to the sensor at any incidence: intensity near 1
MATERIAL_ID = {name: index for index, name in enumerate(MATERIALS)}

_BOX_CORNERS = (
    np.array(
        [[-1, -1, -1], [1, -1, -1], [1, 1, -1], [-1, 1, -1], [-1, -1, 1], [1, -1, 1], [1, 1, 1], [-1, 1, 1]],
        dtype=np.float64,
    )
    * 0.5
)
_BOX_FACES = np.array(
    [
        [0, 2, 1],
        [0, 3, 2],
        [4, 5, 6],
        [4, 6, 7],
        [0, 1, 5],
        [0, 5, 4],
        [1, 2, 6],
        [1, 6, 5],
        [2, 3, 7],
        [2, 7, 6],
        [3, 0, 4],
        [3, 4, 7],
    ]
)


@dataclass
class Mesh:
    """A triangle mesh with one material id a triangle."""

    vertices: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    triangles: np.ndarray = field(default_factory=lambda: np.zeros((0, 3), dtype=np.int64))
    materials: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int32))

    @staticmethod
    def concatenate(parts: "list[Mesh]") -> "Mesh":
        parts = [p for p in parts if len(p.triangles)]
        if not parts:
            return Mesh()
        offsets = np.cumsum([0] + [len(p.vertices) for p in parts[:-1]])
        return Mesh(
            np.concatenate([p.vertices for p in parts]),
            np.concatenate([p.triangles + o for p, o in zip(parts, offsets, strict=True)]),
            np.concatenate([p.materials for p in parts]).astype(np.int32),
        )

    def transformed(self, rotation: np.ndarray, translation: np.ndarray) -> "Mesh":
        return Mesh(self.vertices @ np.asarray(rotation).T + translation, self.triangles, self.materials)


def boxes(
    centers: np.ndarray, sizes: np.ndarray, yaws: np.ndarray | float = 0.0, material: str | np.ndarray = "concrete"
) -> Mesh:
    """K boxes: (K,3) centres, (K,3) full sizes (length along the yawed x, width, height), (K,) yaw radians."""
    centers = np.atleast_2d(np.asarray(centers, dtype=np.float64))
    sizes = np.broadcast_to(np.atleast_2d(np.asarray(sizes, dtype=np.float64)), centers.shape)
    count = len(centers)
    rotations = rotation_matrices(np.broadcast_to(np.asarray(yaws, dtype=np.float64), (count,)))
    corners = _BOX_CORNERS[None] * sizes[:, None, :]
    vertices = np.einsum("kij,kvj->kvi", rotations, corners) + centers[:, None, :]
    triangles = _BOX_FACES[None] + 8 * np.arange(count)[:, None, None]
    ids = np.full(count, MATERIAL_ID[material]) if isinstance(material, str) else np.asarray(material)
    return Mesh(vertices.reshape(-1, 3), triangles.reshape(-1, 3), np.repeat(ids, 12).astype(np.int32))


def cylinder(radius: float, height: float, segments: int = 10, material: str = "metal", axis: str = "z") -> Mesh:
    """A closed cylinder with its base centred at the origin, along `axis` ('z' up or 'y' sideways, centred)."""
    angles = np.linspace(0, 2 * np.pi, segments, endpoint=False)
    ring = np.stack([radius * np.cos(angles), radius * np.sin(angles)], axis=1)
    bottom = np.column_stack([ring, np.zeros(segments)])
    top = np.column_stack([ring, np.full(segments, height)])
    vertices = np.concatenate([bottom, top, [[0, 0, 0], [0, 0, height]]])
    i = np.arange(segments)
    j = (i + 1) % segments
    sides = np.concatenate([np.stack([i, j, j + segments], 1), np.stack([i, j + segments, i + segments], 1)])
    caps = np.concatenate(
        [
            np.stack([np.full(segments, 2 * segments), j, i], 1),
            np.stack([np.full(segments, 2 * segments + 1), i + segments, j + segments], 1),
        ]
    )
    triangles = np.concatenate([sides, caps])
    if axis == "y":
        vertices = vertices[:, [0, 2, 1]] - [0, height / 2, 0]
        triangles = triangles[:, ::-1]
    return Mesh(vertices, triangles, np.full(len(triangles), MATERIAL_ID[material], dtype=np.int32))


@functools.cache
def _icosphere(subdivisions: int) -> tuple[np.ndarray, np.ndarray]:
    """Unit icosphere (vertices, triangles), built once per subdivision level and shared read-only."""
    import trimesh

    sphere = trimesh.creation.icosphere(subdivisions=subdivisions)
    vertices, triangles = np.array(sphere.vertices), np.array(sphere.faces, dtype=np.int64)
    vertices.setflags(write=False)
    triangles.setflags(write=False)
    return vertices, triangles


def blob(
    center: np.ndarray,
    radii: np.ndarray,
    rng: np.random.Generator,
    roughness: float = 0.15,
    subdivisions: int = 2,
    material: str = "foliage",
) -> Mesh:
    """An ellipsoid (radii (3,) metres) whose surface is pushed in and out at random: tree crowns, bushes."""
    vertices, triangles = _icosphere(subdivisions)
    bumps = 1.0 + roughness * rng.uniform(-1, 1, len(vertices))
    vertices = vertices * bumps[:, None] * np.asarray(radii) + np.asarray(center)
    return Mesh(vertices, triangles, np.full(len(triangles), MATERIAL_ID[material], dtype=np.int32))


def sphere(center: np.ndarray, radius: float, material: str = "skin", subdivisions: int = 1) -> Mesh:
    vertices, triangles = _icosphere(subdivisions)
    return Mesh(
        vertices * radius + np.asarray(center),
        triangles,
        np.full(len(triangles), MATERIAL_ID[material], dtype=np.int32),
    )


def prism(bottom: np.ndarray, top: np.ndarray, material: str) -> Mesh:
    """A closed solid between two 4-corner rings ((4,3) each, counter-clockwise seen from above)."""
    vertices = np.concatenate([bottom, top])
    faces = [[0, 2, 1], [0, 3, 2], [4, 5, 6], [4, 6, 7]]
    for a in range(4):
        b = (a + 1) % 4
        faces += [[a, b, b + 4], [a, b + 4, a + 4]]
    return Mesh(vertices, np.array(faces), np.full(len(faces), MATERIAL_ID[material], dtype=np.int32))


def rounded_box(
    center: np.ndarray, size: np.ndarray, roundness: float = 0.3, material: str = "paint", subdivisions: int = 3
) -> Mesh:
    """A box of full `size` (3,) metres with rounded edges (a superellipsoid): `roundness` 1 is an ellipsoid,
    near 0 a box."""
    vertices, triangles = _icosphere(subdivisions)
    vertices = np.sign(vertices) * np.abs(vertices) ** roundness * (np.asarray(size) / 2) + np.asarray(center)
    return Mesh(vertices, triangles, np.full(len(triangles), MATERIAL_ID[material], dtype=np.int32))
