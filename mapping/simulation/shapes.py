"""Meshes of trees, bushes and the carrier car's body (vehicles: `vehicles`; people: `people`).

Trees and bushes stand on their own origin; the carrier car is in the sensor frame.
"""

import numpy as np

from mapping.simulation.meshes import Mesh, blob, cylinder, rounded_box
from mapping.simulation.sensors import Sensor

CROWN_CLEARANCE = 3.4
EGO_CABIN_HEIGHT = 0.62  # metres from the carrier car's belt line to its roof


def tree_mesh(rng: np.random.Generator, height: float, crown_radius: float) -> Mesh:
    """A trunk and a lumpy crown whose lowest leaves clear a bus (`CROWN_CLEARANCE` metres)."""
    centre = max(height - crown_radius, CROWN_CLEARANCE + 1.45 * crown_radius)
    trunk = cylinder(rng.uniform(0.12, 0.25), centre, 8, "bark")
    crown = blob(
        [0, 0, centre],
        [crown_radius, crown_radius * rng.uniform(0.85, 1.15), crown_radius * rng.uniform(0.8, 1.2)],
        rng,
        0.2,
        2,
    )
    return Mesh.concatenate([trunk, crown])


def bush_mesh(rng: np.random.Generator, radius: float) -> Mesh:
    return blob([0, 0, radius * 0.6], [radius, radius * rng.uniform(0.7, 1.3), radius * 0.75], rng, 0.25, 1)


def hedge_mesh(rng: np.random.Generator, length: float) -> Mesh:
    """A trimmed hedge `length` metres long along x: a rounded block of porous foliage, 0.6-1.8 m high."""
    height, depth = rng.uniform(0.6, 1.8), rng.uniform(0.5, 1.1)
    return rounded_box([0, 0, height / 2], [length, depth, height], 0.35, "foliage")


def ego_body_mesh(sensor: Sensor) -> Mesh:
    """The carrier car in the sensor frame: a rounded lower body up to the bonnet and a shorter, narrower
    cabin up to the roof `ego_body[2]` metres below the sensor origin. The cabin blocks the steepest rays
    ahead and behind (the blind zone is longer than wide); the bonnet and boot return a few points."""
    length, width, roof_depth, centre_x = sensor.ego_body
    ground = -sensor.mount_height
    belt = -roof_depth - EGO_CABIN_HEIGHT
    lower = rounded_box([centre_x, 0.0, (ground + belt) / 2], [length, width, belt - ground], 0.25, "ego_paint")
    cabin = rounded_box(
        [centre_x, 0.0, belt - 0.1 + (EGO_CABIN_HEIGHT + 0.1) / 2],
        [0.55 * length, width - 0.2, EGO_CABIN_HEIGHT + 0.1],
        0.35,
        "ego_paint",
    )
    return Mesh.concatenate([lower, cabin])
