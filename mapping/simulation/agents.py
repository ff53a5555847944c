"""Traffic participants: their classes, bodies and trajectories (the behaviours that make them: `traffic`).

Every agent moves at some time during the drive (things that never move belong to the static scene).
"""

import json
import os
from dataclasses import dataclass

import numpy as np

from mapping.simulation.paths import Path
from mapping.simulation.people import CyclistBody, PersonBody, sample_cyclist, sample_person
from mapping.simulation.routes import Route
from mapping.simulation.terrain import Terrain
from mapping.simulation.trajectory import Motion, Trajectory
from mapping.simulation.vehicles import VehicleBody, sample_vehicle

SAMPLE_DT = 0.05
MOVING_SPEED = 0.1  # m/s: faster than this counts as moving at that instant

# SemanticKITTI classes: (moving, at rest)
CLASSES = {
    "car": (252, 10),
    "van": (258, 18),
    "truck": (258, 18),
    "bus": (259, 20),
    "cyclist": (253, 31),
    "pedestrian": (254, 30),
}
TRAFFIC_MIX = {"car": 0.72, "van": 0.12, "truck": 0.07, "bus": 0.09}  # shares of the vehicles in traffic
PARKED_MIX = {"car": 0.88, "van": 0.09, "truck": 0.03}  # shares of the parked vehicles and those that park
Body = VehicleBody | PersonBody | CyclistBody
BODY_TYPES = {"vehicle": VehicleBody, "person": PersonBody, "cyclist": CyclistBody}


def sample_body(rng: np.random.Generator, kind: str) -> Body:
    """A fresh body for an agent of `kind` (a key of CLASSES)."""
    if kind == "pedestrian":
        return sample_person(rng)
    if kind == "cyclist":
        return sample_cyclist(rng)
    return sample_vehicle(rng, kind)


def draw_kind(rng: np.random.Generator, mix: dict[str, float]) -> str:
    """A vehicle kind drawn with the shares of `mix` (normalised to sum 1)."""
    shares = np.array(list(mix.values()))
    return str(list(mix)[rng.choice(len(mix), p=shares / shares.sum())])


@dataclass
class Agent:
    """One traffic participant with its trajectory in the world frame (ground point under its centre)."""

    id: int
    kind: str  # key of CLASSES
    behaviour: str
    trajectory: Trajectory
    body: Body

    def __post_init__(self) -> None:
        self.length, self.width, self.height = self.body.dimensions

    @property
    def shape(self) -> str:
        """The vehicle's style (sedan, suv, van, ...), or "pedestrian" / "cyclist"."""
        return self.body.style if isinstance(self.body, VehicleBody) else self.kind

    @property
    def moving_class(self) -> int:
        return CLASSES[self.kind][0]

    @property
    def static_class(self) -> int:
        return CLASSES[self.kind][1]

    def to_json(self) -> dict:
        return {
            "id": self.id,
            "instance": self.id + 1,
            "kind": self.kind,
            "shape": self.shape,
            "behaviour": self.behaviour,
            "moving_class": self.moving_class,
            "static_class": self.static_class,
            "box": {"length": self.length, "width": self.width, "height": self.height},
            "body": {"type": _body_type(self.body), **self.body.to_json()},
            "trajectory": self.trajectory.to_json(),
        }


def read_agents(path: str | os.PathLike) -> list[Agent]:
    """The agents of a simulated drive from its agents.json, trajectories included."""
    from mosmap_common import DataError, existing_file

    path = existing_file(path, "agents")
    try:
        document = json.loads(path.read_text())
        return [
            Agent(
                a["id"],
                a["kind"],
                a["behaviour"],
                Trajectory.from_json(a["trajectory"]),
                BODY_TYPES[a["body"]["type"]].from_json({k: v for k, v in a["body"].items() if k != "type"}),
            )
            for a in document["agents"]
        ]
    except (ValueError, KeyError, TypeError) as error:
        raise DataError(f"{path}: not a simulated drive's agents file ({error!r})") from None


def _body_type(body: Body) -> str:
    return next(name for name, cls in BODY_TYPES.items() if isinstance(body, cls))


@dataclass
class ParkingSpot:
    """A parking place: centre (2,), the unit direction (2,) of the traffic in the lane beside it, the street's
    index, the arc length on it and the side (+1 left of the centre line, -1 right)."""

    centre: np.ndarray
    direction: np.ndarray
    street: int
    s: float
    side: float


@dataclass
class EgoMotion(Motion):
    """The ego's motion along its lane `path` (lane `lane`, 0 next to the centre line), which follows `route`,
    for agents that drive relative to it."""

    path: Path
    route: Route
    lane: int


def body_trajectory(
    path: Path, s: np.ndarray, speed: np.ndarray, terrain: Terrain, upright: bool, times: np.ndarray
) -> Trajectory:
    """Pose samples of a body moving along `path` with arc length `s` (K,) at uniform `times` (K,)."""
    x, y, heading = path.at(s)
    if upright:
        pitch = roll = np.zeros_like(x)
    else:
        pitch, roll = terrain.slope_angles(x, y, heading)
    z = terrain.surface(x, y)
    return Trajectory(
        float(times[0]), SAMPLE_DT, np.stack([x, y, z], axis=1), heading, pitch, roll, speed, s - s[0]
    ).rounded()
