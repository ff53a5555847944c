"""Meshes of traffic participants in their own frame: origin on the ground under the footprint centre, x forward.

Parked and moving vehicles share these shapes. Pedestrians come in gait poses: legs and arms swung by a
given angle, so a walking person is not a rigid box.
"""

from dataclasses import dataclass

import numpy as np

from mapping.simulation.geometry import rotation_matrices
from mapping.simulation.meshes import Mesh, blob, boxes, cylinder, prism, sphere


@dataclass(frozen=True)
class VehicleSpec:
    """Outer dimensions (metres) and proportions of a vehicle body."""

    length: float
    width: float
    height: float
    cabin_start: float  # fraction of the length from the rear where the cabin starts
    cabin_end: float  # fraction where the windscreen meets the bonnet
    body_top: float  # height of the belt line (metres)
    wheel_radius: float = 0.32


VEHICLES = {
    "sedan": VehicleSpec(4.6, 1.80, 1.45, 0.18, 0.70, 0.90),
    "hatchback": VehicleSpec(4.0, 1.75, 1.50, 0.05, 0.68, 0.92),
    "suv": VehicleSpec(4.7, 1.90, 1.75, 0.05, 0.74, 1.05, 0.36),
    "van": VehicleSpec(5.3, 2.00, 2.30, 0.00, 0.84, 1.05, 0.34),
    "bus": VehicleSpec(11.5, 2.50, 3.10, 0.00, 0.97, 1.10, 0.48),
}
CAR_SHAPES = ("sedan", "hatchback", "suv")
CROWN_CLEARANCE = 3.4
GAIT_POSES = 9  # leg swings a pedestrian mesh comes in, from -MAX_SWING to +MAX_SWING
MAX_SWING = 0.45  # radians: leg swing of a brisk walk
STRIDE = 1.4  # metres a gait cycle


def vehicle_mesh(spec: VehicleSpec) -> Mesh:
    """Lower body, sloped cabin, four wheels."""
    half_l, half_w = spec.length / 2, spec.width / 2
    clearance = spec.wheel_radius * 0.7
    body = boxes(
        [[0, 0, (clearance + spec.body_top) / 2]], [[spec.length, spec.width, spec.body_top - clearance]], 0.0, "paint"
    )
    x0 = -half_l + spec.cabin_start * spec.length
    x1 = -half_l + spec.cabin_end * spec.length
    inset = 0.12 * (x1 - x0)
    lower = np.array(
        [
            [x0, -half_w, spec.body_top],
            [x1, -half_w, spec.body_top],
            [x1, half_w, spec.body_top],
            [x0, half_w, spec.body_top],
        ]
    )
    top_w = half_w - 0.12
    upper = np.array(
        [
            [x0 + inset * 0.5, -top_w, spec.height],
            [x1 - inset * 1.6, -top_w, spec.height],
            [x1 - inset * 1.6, top_w, spec.height],
            [x0 + inset * 0.5, top_w, spec.height],
        ]
    )
    cabin = prism(lower, upper, "glass" if spec.height < 2 else "paint")
    wheel_x = half_l - 0.8 * spec.wheel_radius - 0.45
    wheels = [
        cylinder(spec.wheel_radius, 0.24, 12, "tyre", axis="y").transformed(
            np.eye(3), [x, y * (half_w - 0.13), spec.wheel_radius]
        )
        for x in (-wheel_x, wheel_x)
        for y in (-1, 1)
    ]
    return Mesh.concatenate([body, cabin, *wheels])


def _limb(length: float, thickness: float, pivot: np.ndarray, angle: float, material: str) -> Mesh:
    """A box hanging down from `pivot`, swung forward by `angle` radians about the y axis."""
    limb = boxes([[0, 0, -length / 2]], [[thickness, thickness, length]], 0.0, material)
    rotation = rotation_matrices(np.zeros(1), np.array([-angle]))[0]
    return limb.transformed(rotation, pivot)


def pedestrian_mesh(height: float, swing: float) -> Mesh:
    """A person `height` metres tall with legs swung by +-`swing` radians and arms opposite."""
    scale = height / 1.75
    hip = 0.90 * scale
    legs = [
        _limb(hip, 0.15 * scale, np.array([0, side * 0.10 * scale, hip]), sign * swing, "cloth")
        for side, sign in ((-1, 1), (1, -1))
    ]
    shoulder = 1.45 * scale
    arms = [
        _limb(0.62 * scale, 0.09 * scale, np.array([0, side * 0.23 * scale, shoulder]), -sign * 0.6 * swing, "cloth")
        for side, sign in ((-1, 1), (1, -1))
    ]
    torso = boxes(
        [[0, 0, (hip + shoulder + 0.05 * scale) / 2]],
        [[0.24 * scale, 0.40 * scale, shoulder + 0.05 * scale - hip]],
        0.0,
        "cloth",
    )
    head = sphere([0, 0, height - 0.12 * scale], 0.115 * scale, "skin")
    return Mesh.concatenate([*legs, *arms, torso, head])


def pedestrian_box(height: float) -> tuple[float, float]:
    """(length, width) metres of the box around a pedestrian in every gait pose."""
    extent = np.abs(pedestrian_mesh(height, MAX_SWING).vertices).max(axis=0)
    return 2 * float(extent[0]), 2 * float(extent[1])


def cyclist_mesh() -> Mesh:
    """A bicycle (two wheels, frame) with a seated rider leaning forward."""
    wheels = [cylinder(0.34, 0.05, 14, "tyre", axis="y").transformed(np.eye(3), [x, 0, 0.34]) for x in (-0.53, 0.53)]
    frame = boxes(
        [[0, 0, 0.55], [0.35, 0, 0.85], [-0.2, 0, 0.75]],
        [[1.0, 0.05, 0.05], [0.05, 0.5, 0.05], [0.3, 0.12, 0.06]],
        0.0,
        "metal",
    )
    legs = [
        _limb(0.85, 0.13, np.array([-0.2, side * 0.11, 0.95]), angle, "cloth")
        for side, angle in ((-1, 0.35), (1, -0.1))
    ]
    torso = boxes([[0.0, 0, 1.2]], [[0.25, 0.38, 0.6]], 0.0, "cloth")
    torso = torso.transformed(rotation_matrices(np.zeros(1), np.array([0.45]))[0], [-0.05, 0, 0.0])
    arms = boxes([[0.25, side * 0.2, 1.18] for side in (-1, 1)], [[0.45, 0.08, 0.08]] * 2, 0.0, "cloth")
    head = sphere([0.22, 0, 1.62], 0.12, "skin")
    return Mesh.concatenate([*wheels, frame, *legs, torso, arms, head])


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
