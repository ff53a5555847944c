"""Small street clutter: bins, bollards, benches, parked bicycles, hydrants, planters, cabinets, short posts.

`clutter_item(rng)` draws one item (or a small group: a row of bollards, a rack of bicycles) as a mesh in
its own frame: origin on the ground, x along the kerb, z up. All are lower than 1.5 m and single pieces
(a bin, a bollard, a hydrant) under about 1 m, as the small static clusters of real street scans are.
"""

import numpy as np

from mapping.simulation.geometry import rotation_matrices
from mapping.simulation.meshes import MATERIAL_ID, Mesh, boxes, cylinder
from mapping.simulation.people import bicycle_mesh
from mapping.simulation.shapes import bush_mesh

ITEMS = {  # item: share of the clutter
    "bin": 0.22,
    "bollards": 0.2,
    "bicycles": 0.14,
    "bench": 0.1,
    "hydrant": 0.08,
    "planter": 0.1,
    "cabinet": 0.08,
    "post": 0.08,
}


def clutter_item(rng: np.random.Generator) -> Mesh:
    """One item of street clutter drawn with the shares of `ITEMS`."""
    item = list(ITEMS)[rng.choice(len(ITEMS), p=list(ITEMS.values()))]
    if item == "bin":
        height = rng.uniform(0.85, 1.05)
        return boxes([[0, 0, height / 2]], [[rng.uniform(0.5, 0.75), rng.uniform(0.55, 0.8), height]], 0.0, "plastic")
    if item == "bollards":
        count, spacing, height = int(rng.integers(2, 6)), rng.uniform(1.2, 2.0), rng.uniform(0.6, 1.0)
        radius = rng.uniform(0.06, 0.12)
        return Mesh.concatenate(
            [
                cylinder(radius, height, 8, "metal").transformed(np.eye(3), [(k - (count - 1) / 2) * spacing, 0, 0])
                for k in range(count)
            ]
        )
    if item == "bicycles":
        count = int(rng.integers(1, 5))
        turn = rotation_matrices(np.array([np.pi / 2]))[0]  # bicycles stand across the kerb line
        bikes = [
            bicycle_mesh(rng.uniform(0.3, 0.36)).transformed(turn, [(k - (count - 1) / 2) * 0.75, 0, 0])
            for k in range(count)
        ]
        return Mesh.concatenate(bikes)
    if item == "bench":
        length = rng.uniform(1.5, 2.2)
        return boxes(
            [[0, 0, 0.44], [0, 0.22, 0.7], [-length / 2 + 0.1, 0, 0.21], [length / 2 - 0.1, 0, 0.21]],
            [[length, 0.45, 0.06], [length, 0.05, 0.4], [0.06, 0.45, 0.42], [0.06, 0.45, 0.42]],
            0.0,
            np.array([MATERIAL_ID[m] for m in ("wood", "wood", "metal", "metal")]),
        )
    if item == "hydrant":
        return Mesh.concatenate(
            [
                cylinder(0.12, 0.65, 10, "paint_mid"),
                cylinder(0.08, 0.15, 8, "paint_mid").transformed(np.eye(3), [0, 0, 0.65]),
            ]
        )
    if item == "planter":
        size = rng.uniform(0.6, 1.0)
        pot = boxes([[0, 0, 0.25]], [[size, size, 0.5]], 0.0, "concrete")
        return Mesh.concatenate([pot, bush_mesh(rng, size * 0.45).transformed(np.eye(3), [0, 0, 0.4])])
    if item == "cabinet":
        height = rng.uniform(0.9, 1.3)
        return boxes([[0, 0, height / 2]], [[rng.uniform(0.5, 0.9), rng.uniform(0.3, 0.45), height]], 0.0, "metal")
    height = rng.uniform(0.9, 1.4)
    return Mesh.concatenate(
        [cylinder(0.04, height, 6, "metal"), boxes([[0.03, 0, height - 0.15]], [[0.02, 0.3, 0.3]], 0.0, "sign")]
    )
