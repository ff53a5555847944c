"""Traffic participants and their behaviours: cars, vans, buses, cyclists and pedestrians around the ego drive.

Every agent moves at some time during the drive (things that never move belong to the static scene).
Behaviours: oncoming traffic, a lead and a follow car in the ego lane (the ego's own motion shifted in
time, so they stop and go with it), cross traffic at junctions, cars that park in a free spot during the
drive, cars that leave a spot, cyclists, pedestrians walking on sidewalks and across streets, some
standing and then walking. Candidates that would collide with the ego or an accepted agent are dropped.
"""

import json
import os
from dataclasses import dataclass, replace

import numpy as np

from mapping.simulation.geometry import smoothstep
from mapping.simulation.people import CyclistBody, PersonBody, sample_cyclist, sample_person
from mapping.simulation.routes import Path, grid_route, junctions_along, lane_corners
from mapping.simulation.streets import LANE_WIDTH, PARKING_WIDTH, StreetGrid, Terrain
from mapping.simulation.trajectory import SpeedPlan, Stop, Trajectory, plan_motion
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
PARKING_OFFSET = LANE_WIDTH + PARKING_WIDTH / 2
CYCLE_OFFSET = LANE_WIDTH - 0.35  # metres right of the centre line: cyclists ride at the lane's right edge
PLATOON_SHARE = 0.3  # oncoming vehicles that lead a queue of 2-5 more
GROUP_SHARE = 0.35  # walkers who walk with 1-3 others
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
    """A parking place: centre (2,), the street's unit direction (2,) with the spot on the right, and the
    street axis."""

    centre: np.ndarray
    direction: np.ndarray
    axis: int


@dataclass
class EgoMotion:
    """The ego's path and its arc length over time, for agents that drive relative to it."""

    path: Path
    times: np.ndarray
    s: np.ndarray
    start_speed: float
    waypoints: list[np.ndarray]

    def s_at(self, t: np.ndarray) -> np.ndarray:
        t = np.asarray(t, dtype=np.float64)
        before = self.s[0] + self.start_speed * (t - self.times[0])
        return np.where(t < self.times[0], before, np.interp(t, self.times, self.s))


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


class AgentFactory:
    """Builds agents for one drive; every candidate is checked against the ego and the agents accepted so far."""

    def __init__(
        self, rng: np.random.Generator, grid: StreetGrid, terrain: Terrain, ego: EgoMotion, duration: float
    ) -> None:
        self.rng = rng
        self.grid = grid
        self.terrain = terrain
        self.ego = ego
        self.duration = duration
        self.times = np.arange(0.0, duration + 1.0 + SAMPLE_DT / 2, SAMPLE_DT)
        self.agents: list[Agent] = []
        self._check_times = self.times[::2]
        ego_xy, ego_heading = self._ego_pose(self._check_times)
        self._footprints = [(ego_xy, ego_heading, *self._circles_of(4.8, 1.9))]

    def _ego_pose(self, times: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        x, y, heading = self.ego.path.at(self.ego.s_at(times))
        return np.stack([x, y], axis=1), heading

    @staticmethod
    def _circles_of(length: float, width: float) -> tuple[np.ndarray, float]:
        count = max(1, int(np.ceil(length / width)) + 1)
        return np.linspace(-(length - width) / 2, (length - width) / 2, count), width / 2

    def _collides(self, trajectory: Trajectory, length: float, width: float) -> bool:
        sample = trajectory.sample(self._check_times)
        xy, heading = sample["position"][:, :2], sample["yaw"]
        offsets, radius = self._circles_of(length, width)
        mine = (
            xy[:, None, :] + offsets[None, :, None] * np.stack([np.cos(heading), np.sin(heading)], axis=1)[:, None, :]
        )
        for other_xy, other_heading, other_offsets, other_radius in self._footprints:
            near = np.linalg.norm(xy - other_xy, axis=1) < (length + np.ptp(other_offsets) + 2 * other_radius) / 2 + 1.0
            if not near.any():
                continue
            theirs = (
                other_xy[near][:, None, :]
                + other_offsets[None, :, None]
                * np.stack([np.cos(other_heading[near]), np.sin(other_heading[near])], axis=1)[:, None, :]
            )
            gaps = np.linalg.norm(mine[near][:, :, None, :] - theirs[:, None, :, :], axis=-1)
            if (gaps < radius + other_radius).any():
                return True
        return False

    def add(
        self,
        kind: str,
        behaviour: str,
        path: Path,
        plan: SpeedPlan,
        s_start: float = 0.0,
        s_override: tuple[np.ndarray, np.ndarray] | None = None,
        body: Body | None = None,
    ) -> Agent | None:
        """Plan, check and keep one agent (a fresh body of `kind` unless `body` is given); returns None when
        it collides or never moves during the drive."""
        s, speed = s_override if s_override is not None else plan_motion(path, plan, self.times, s_start)
        trajectory = body_trajectory(path, s, speed, self.terrain, kind in ("pedestrian", "cyclist"), self.times)
        during = self.times <= self.duration
        if not (trajectory.speed[during] > MOVING_SPEED).any():
            return None
        agent = Agent(len(self.agents), kind, behaviour, trajectory, body or sample_body(self.rng, kind))
        if self._collides(trajectory, agent.length, agent.width):
            return None
        self.agents.append(agent)
        sample = trajectory.sample(self._check_times)
        self._footprints.append(
            (sample["position"][:, :2], sample["yaw"], *self._circles_of(agent.length, agent.width))
        )
        return agent

    def ego_time_for(self, s: float) -> float:
        return float(np.interp(s, self.ego.s, self.ego.times))

    def add_ego_lane_companions(self) -> None:
        """Cars ahead of the ego (a queue of 1-3) and one following it, all in the ego lane, stopping and going
        with it: each drives the ego's own motion delayed by a reaction lag, at its own gap."""
        for sign in (1, -1):
            if self.rng.random() > 0.55:
                continue
            lag, gap = 0.0, 0.0
            for _ in range(int(self.rng.integers(1, 4)) if sign > 0 else 1):
                lag += float(self.rng.uniform(1.0, 2.5))
                gap += float(self.rng.uniform(12.0, 25.0))
                s = self.ego.s_at(self.times + sign * lag) + sign * gap
                self.add(
                    draw_kind(self.rng, TRAFFIC_MIX) if sign < 0 else "car",
                    "lead" if sign > 0 else "follow",
                    self.ego.path,
                    SpeedPlan(0.0),
                    s_override=(s, np.gradient(s, self.times)),
                )

    def add_oncoming(self, count: int) -> None:
        """Vehicles and cyclists in the opposite lane of the ego's streets, meeting the ego during the drive."""
        waypoints = self.ego.waypoints[::-1]
        lanes = {
            "vehicle": Path.from_polyline(lane_corners(waypoints, LANE_WIDTH / 2)),
            "cyclist": Path.from_polyline(lane_corners(waypoints, LANE_WIDTH - 0.45)),
        }
        for _ in range(count):
            cyclist = self.rng.random() < 0.2
            path = lanes["cyclist" if cyclist else "vehicle"]
            meet = self.rng.uniform(-5.0, self.duration + 5.0)
            platoon = 0 if cyclist or self.rng.random() > PLATOON_SHARE else int(self.rng.integers(2, 6))
            cruise = self.rng.uniform(4.0, 7.0) if cyclist else self.rng.uniform(5.0 if platoon else 7.0, 13.0)
            s_meet = path.length - self.ego.s_at(meet) + self.rng.uniform(-20, 40)
            s_start = float(np.clip(s_meet - cruise * meet, 0, path.length - 50))
            stops = (
                (Stop(s_start + self.rng.uniform(10, 60), self.rng.uniform(1, 4) + 2 * bool(platoon)),)
                if platoon or self.rng.random() < 0.3
                else ()
            )
            plan = SpeedPlan(cruise, start_speed=cruise, stops=stops)
            if cyclist:
                self.add("cyclist", "oncoming", path, plan, s_start)
                continue
            kinds = [draw_kind(self.rng, TRAFFIC_MIX) for _ in range(1 + platoon)]
            gaps = np.cumsum([0.0] + [self.rng.uniform(6.5, 9.0) + 6.0 * (k == "bus") for k in kinds[1:]])
            self.add_group(kinds, ["oncoming"] + ["queue"] * platoon, [path] * len(kinds), plan, s_start, gaps)

    def add_group(
        self,
        kinds: list[str],
        behaviours: list[str],
        paths: list[Path],
        plan: SpeedPlan,
        s_start: float,
        shifts: np.ndarray,
    ) -> None:
        """Agents that move as one (a queue of cars, a group of people): member k on `paths[k]` follows `plan`
        `shifts[k]` metres behind the first, its stops shifted with it, so the group stops and goes together."""
        for kind, behaviour, path, shift in zip(kinds, behaviours, paths, shifts, strict=True):
            if s_start - shift < 0:
                continue
            stops = tuple(Stop(stop.s - shift, stop.dwell) for stop in plan.stops)
            self.add(kind, behaviour, path, replace(plan, stops=stops), s_start - shift)

    def add_cyclists(self, count: int) -> None:
        """Cyclists riding ahead of the ego at the right edge of its lane, overtaken during the drive."""
        path = Path.from_polyline(lane_corners(self.ego.waypoints, CYCLE_OFFSET))
        for _ in range(count):
            passed = self.rng.uniform(0.2, 1.0) * self.duration
            cruise = self.rng.uniform(3.5, 6.5)
            s_start = float(self.ego.s_at(passed) - cruise * passed + self.rng.uniform(-5, 30))
            if s_start > 0:
                self.add("cyclist", "rides_ahead", path, SpeedPlan(cruise, start_speed=cruise), s_start)

    def junctions_on_route(self) -> list[tuple[np.ndarray, float, int]]:
        """(junction centre, ego arc length there, axis of the ego's street there) for junctions the ego passes."""
        return [
            (centre, s, 0 if abs(np.cos(heading)) > 0.7 else 1)
            for centre, s, heading in junctions_along(self.ego.path, self.grid)
        ]

    def add_cross_traffic(self, per_junction: int) -> None:
        """Vehicles on the cross streets of the ego's junctions, passing near the time the ego gets there."""
        for centre, s_junction, axis in self.junctions_on_route():
            t_junction = self.ego_time_for(s_junction)
            if t_junction > self.duration + 8:
                continue
            for _ in range(per_junction):
                direction = np.zeros(2)
                direction[1 - axis] = self.rng.choice([-1.0, 1.0])
                cruise = self.rng.uniform(6.0, 12.0)
                arrive = t_junction + self.rng.uniform(-6, 6)
                start = centre - direction * max(15.0, cruise * max(arrive, 0.5))
                path = Path.from_polyline(
                    lane_corners(
                        grid_route(
                            self.grid,
                            self.rng,
                            start,
                            direction,
                            400.0,
                            0.3,
                            first_turn_after=np.linalg.norm(centre - start) + 1,
                        ),
                        LANE_WIDTH / 2,
                    )
                )
                stops = (
                    (Stop(np.linalg.norm(centre - start) - 12.0, self.rng.uniform(1, 5)),)
                    if self.rng.random() < 0.4
                    else ()
                )
                self.add(
                    draw_kind(self.rng, TRAFFIC_MIX),
                    "cross",
                    path,
                    SpeedPlan(cruise, start_speed=cruise, stops=tuple(s for s in stops if s.s > 5)),
                )

    def add_parking_manoeuvres(self, spots: list[ParkingSpot], count: int) -> None:
        """Cars that drive up and park in a free spot during the drive, and parked cars that pull out and leave."""
        order = self.rng.permutation(len(spots))
        used = 0
        for index in order:
            if used >= 2 * count:
                break
            spot = spots[index]
            leaving = used % 2 == 1
            t_event = self.rng.uniform(0.1, 0.8) * self.duration
            ahead = float(np.dot(spot.centre - self._ego_pose(np.array([t_event]))[0][0], spot.direction))
            kind = draw_kind(self.rng, PARKED_MIX)
            shift = PARKING_OFFSET - LANE_WIDTH / 2
            if leaving:
                path = _lane_change_path(spot.centre, spot.direction, 0.0, 160.0, 0.0, shift, 2.0, 14.0)
                plan = SpeedPlan(self.rng.uniform(6, 10), accel=1.2, start_delay=t_event)
                agent = self.add(kind, "leaves_spot", path, plan)
            else:
                cruise = self.rng.uniform(6, 9)
                approach = float(np.clip(cruise * t_event + cruise**2 / 5, 20, 150))
                path = _lane_change_path(spot.centre, spot.direction, -approach, 10.0, shift, 0.0, -14.0, -1.0)
                plan = SpeedPlan(cruise, start_speed=cruise, decel=2.0, stops=(Stop(approach, np.inf),))
                agent = self.add(kind, "parks", path, plan)
            if agent is not None and abs(ahead) < 150:
                used += 1

    def add_pedestrians(self, walkers: int, crossers_per_junction: int) -> None:
        """People walking along the ego's sidewalks (some standing first, some pausing) and crossing at junctions."""
        for _ in range(walkers):
            t = self.rng.uniform(0, self.duration)
            s = self.ego.s_at(t) + self.rng.uniform(-30, 90)
            x, y, heading = self.ego.path.at(np.array([s]))
            axis = 0 if abs(np.cos(heading[0])) > 0.7 else 1
            street = min(self.grid.streets(axis), key=lambda st: abs(st.offset - (y[0] if axis == 0 else x[0])))
            side = self.rng.choice([-1.0, 1.0])
            direction = np.zeros(2)
            direction[axis] = self.rng.choice([-1.0, 1.0])
            start = np.array([x[0], y[0]])
            start[1 - axis] = street.offset + side * (street.half_road + 0.65 * street.sidewalk)
            self._walker(start, direction, self.rng.uniform(40, 120), "walks")
        for centre, s_junction, axis in self.junctions_on_route():
            if self.ego_time_for(s_junction) > self.duration + 10:
                continue
            cross_street = min(self.grid.streets(1 - axis), key=lambda st: abs(st.offset - centre[axis]))
            ego_street = min(self.grid.streets(axis), key=lambda st: abs(st.offset - centre[1 - axis]))
            for _ in range(crossers_per_junction):
                direction = np.zeros(2)
                direction[1 - axis] = self.rng.choice([-1.0, 1.0])
                start = centre.copy()
                start[axis] += self.rng.choice([-1.0, 1.0]) * (cross_street.half_road + 0.5 * cross_street.sidewalk)
                before = self.rng.uniform(3, 15) + ego_street.half_road
                start[1 - axis] -= direction[1 - axis] * before
                curb_wait = (
                    Stop(before - ego_street.half_road - 0.4, self.rng.uniform(0.5, 5))
                    if self.rng.random() < 0.6
                    else None
                )
                self._walker(
                    start,
                    direction,
                    before + ego_street.half_road + self.rng.uniform(5, 30),
                    "crosses_street",
                    curb_wait,
                )

    def _walker(
        self, start: np.ndarray, direction: np.ndarray, distance: float, behaviour: str, stop: Stop | None = None
    ) -> None:
        """A pedestrian (or a group of 2-4 side by side and staggered) walking `distance` metres from `start`."""
        lead_in = 3.0
        stops = [Stop(stop.s + lead_in, stop.dwell)] if stop is not None and stop.s > 0.5 else []
        if self.rng.random() < 0.25:
            stops.append(Stop(lead_in + self.rng.uniform(2, distance - 2), self.rng.uniform(1, 4)))
        delay = self.rng.uniform(0.2, 0.6) * self.duration if self.rng.random() < 0.3 else 0.0
        speed = self.rng.uniform(1.0, 1.6)
        plan = SpeedPlan(
            speed, accel=1.0, decel=1.5, start_speed=0.0 if delay else speed, start_delay=delay, stops=tuple(stops)
        )
        members = 1 + (int(self.rng.integers(1, 4)) if self.rng.random() < GROUP_SHARE else 0)
        left = np.array([-direction[1], direction[0]])
        lateral = (np.arange(members) - (members - 1) / 2) * 0.75 + self.rng.uniform(-0.1, 0.1, members)
        shifts = self.rng.uniform(-0.6, 0.6, members) * (members > 1)
        paths = [
            Path.from_polyline(np.array([start - direction * lead_in, start + direction * distance]) + offset * left)
            for offset in lateral
        ]
        self.add_group(["pedestrian"] * members, [behaviour] * members, paths, plan, lead_in, shifts)


def _lane_change_path(
    centre: np.ndarray,
    direction: np.ndarray,
    s_from: float,
    s_to: float,
    shift_start: float,
    shift_end: float,
    ramp_from: float,
    ramp_to: float,
) -> Path:
    """A straight path along `direction` from `s_from` to `s_to` metres past a parking spot at `centre`.

    Its offset to the left of the spot (towards the lane) blends from `shift_start` to `shift_end`
    between `ramp_from` and `ramp_to` metres past the spot.
    """
    along = np.arange(s_from, s_to + 0.25, 0.25)
    blend = smoothstep((along - ramp_from) / (ramp_to - ramp_from))
    lateral = shift_start + (shift_end - shift_start) * blend
    left = np.array([-direction[1], direction[0]])
    points = centre + along[:, None] * direction + lateral[:, None] * left
    return Path.from_points(points)
