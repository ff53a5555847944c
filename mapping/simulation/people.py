"""Pedestrians, cyclists and bicycles of varied builds, in their own frame (origin on the ground, x forward).

`sample_person(rng)` draws a build (adults of 1.50-1.98 m with varied shoulders and girth, some children);
`pedestrian_mesh(person, swing)` poses it with legs swung by +-`swing` radians and arms opposite, so a
walking person is not a rigid box. `sample_cyclist(rng)` draws a rider on a bicycle of some wheel size;
`bicycle_mesh` is the bicycle alone, which parked bicycles share.
"""

from dataclasses import asdict, dataclass

import numpy as np

from mapping.simulation.geometry import rotation_matrices
from mapping.simulation.meshes import Mesh, boxes, cylinder, sphere

GAIT_POSES = 9  # leg swings a pedestrian mesh comes in, from -MAX_SWING to +MAX_SWING
MAX_SWING = 0.45  # radians: leg swing of a brisk walk
STRIDE = 1.4  # metres a gait cycle
CHILD_SHARE = 0.08


@dataclass(frozen=True)
class PersonBody:
    """A pedestrian's build: height, shoulder width and torso depth (metres), and whether they carry a bag."""

    height: float
    shoulders: float
    depth: float
    bag: bool

    @property
    def dimensions(self) -> tuple[float, float, float]:
        """(length, width, height) metres of the box around the person in every gait pose."""
        extent = np.abs(pedestrian_mesh(self, MAX_SWING).vertices).max(axis=0)
        return 2 * float(extent[0]), 2 * float(extent[1]), self.height

    def to_json(self) -> dict:
        return asdict(self)

    @staticmethod
    def from_json(data: dict) -> "PersonBody":
        return PersonBody(**data)


@dataclass(frozen=True)
class CyclistBody:
    """A rider (`rider` metres tall) on a bicycle with wheels of `wheel_radius` metres."""

    rider: float
    wheel_radius: float

    @property
    def dimensions(self) -> tuple[float, float, float]:
        extent = np.abs(cyclist_mesh(self).vertices).max(axis=0)
        return 2 * float(extent[0]), 2 * float(extent[1]), float(cyclist_mesh(self).vertices[:, 2].max())

    def to_json(self) -> dict:
        return asdict(self)

    @staticmethod
    def from_json(data: dict) -> "CyclistBody":
        return CyclistBody(**data)


def sample_person(rng: np.random.Generator) -> PersonBody:
    """Adults 1.72 +- 0.09 m (1.50-1.98) with shoulders scaling with height, or a child of 1.05-1.45 m."""
    height = rng.uniform(1.05, 1.45) if rng.random() < CHILD_SHARE else np.clip(rng.normal(1.72, 0.09), 1.5, 1.98)
    scale = height / 1.75
    return PersonBody(
        float(round(height, 3)),
        float(round(scale * rng.uniform(0.36, 0.50), 3)),
        float(round(scale * rng.uniform(0.2, 0.32), 3)),
        bool(rng.random() < 0.3),
    )


def sample_cyclist(rng: np.random.Generator) -> CyclistBody:
    return CyclistBody(float(round(np.clip(rng.normal(1.75, 0.08), 1.55, 1.95), 3)), float(rng.uniform(0.3, 0.36)))


def _limb(length: float, thickness: float, pivot: np.ndarray, angle: float, material: str) -> Mesh:
    """A box hanging down from `pivot`, swung forward by `angle` radians about the y axis."""
    limb = boxes([[0, 0, -length / 2]], [[thickness, thickness, length]], 0.0, material)
    rotation = rotation_matrices(np.zeros(1), np.array([-angle]))[0]
    return limb.transformed(rotation, pivot)


def pedestrian_mesh(person: PersonBody, swing: float) -> Mesh:
    """`person` with legs swung by +-`swing` radians and arms opposite."""
    scale = person.height / 1.75
    hip = 0.90 * scale
    legs = [
        _limb(hip, 0.15 * scale, np.array([0, side * 0.10 * scale, hip]), sign * swing, "cloth")
        for side, sign in ((-1, 1), (1, -1))
    ]
    shoulder = 1.45 * scale
    half = person.shoulders / 2
    arms = [
        _limb(0.62 * scale, 0.09 * scale, np.array([0, side * (half + 0.02), shoulder]), -sign * 0.6 * swing, "cloth")
        for side, sign in ((-1, 1), (1, -1))
    ]
    torso = boxes(
        [[0, 0, (hip + shoulder + 0.05 * scale) / 2]],
        [[person.depth, person.shoulders - 0.02, shoulder + 0.05 * scale - hip]],
        0.0,
        "cloth",
    )
    parts = [*legs, *arms, torso, sphere([0, 0, person.height - 0.12 * scale], 0.115 * scale, "skin")]
    if person.bag:
        parts.append(boxes([[-person.depth / 2 - 0.08, 0, shoulder - 0.25 * scale]], [[0.16, 0.3, 0.4]], 0.0, "cloth"))
    return Mesh.concatenate(parts)


def bicycle_mesh(wheel_radius: float) -> Mesh:
    """Two wheels, a frame, a saddle and handlebars; wheelbase about 3 wheel radii."""
    r = wheel_radius
    axle = 1.6 * r
    wheels = [cylinder(r, 0.05, 14, "tyre", axis="y").transformed(np.eye(3), [x, 0, r]) for x in (-axle, axle)]
    frame = boxes(
        [[0, 0, 1.6 * r], [axle * 0.65, 0, 2.5 * r], [-0.6 * r, 0, 2.2 * r]],
        [[2 * axle * 0.95, 0.05, 0.05], [0.05, 0.5, 0.05], [0.3, 0.12, 0.06]],
        0.0,
        "metal",
    )
    return Mesh.concatenate([*wheels, frame])


def cyclist_mesh(cyclist: CyclistBody) -> Mesh:
    """A bicycle with a seated rider leaning forward."""
    scale = cyclist.rider / 1.75
    saddle = 2.2 * cyclist.wheel_radius + 0.2
    legs = [
        _limb(0.85 * scale, 0.13, np.array([-0.2, side * 0.11, saddle]), angle, "cloth")
        for side, angle in ((-1, 0.35), (1, -0.1))
    ]
    torso = boxes([[0.0, 0, saddle + 0.3 * scale]], [[0.25, 0.38 * scale, 0.6 * scale]], 0.0, "cloth")
    torso = torso.transformed(rotation_matrices(np.zeros(1), np.array([0.45]))[0], [-0.05, 0, 0.0])
    arms = boxes([[0.25, side * 0.2, saddle + 0.25] for side in (-1, 1)], [[0.45, 0.08, 0.08]] * 2, 0.0, "cloth")
    head = sphere([0.22, 0, saddle + 0.7 * scale], 0.12, "skin")
    return Mesh.concatenate([bicycle_mesh(cyclist.wheel_radius), *legs, torso, arms, head])
