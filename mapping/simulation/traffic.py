"""Traffic behaviours around the ego drive, on the streets of its layout (metres, seconds, world frame).

Queues in the ego lane (the ego's own motion shifted in time, so they stop and go with it), queues in the
other lanes of a multi-lane road with their own stop-and-go, oncoming traffic and platoons, cross traffic at
junctions, cars that park in a free spot or leave one, cyclists, pedestrians walking on sidewalks (alone or in
groups, some standing first) and across streets. Vehicles follow lanes, pedestrians stay on sidewalks and
crossings. Candidates that would collide with the ego or an accepted agent are dropped.
"""

from collections.abc import Callable
from dataclasses import replace

import numpy as np

from mapping.simulation.agents import (
    MOVING_SPEED,
    PARKED_MIX,
    SAMPLE_DT,
    TRAFFIC_MIX,
    Agent,
    Body,
    EgoMotion,
    ParkingSpot,
    body_trajectory,
    draw_kind,
    sample_body,
)
from mapping.simulation.geometry import smoothstep
from mapping.simulation.paths import Path
from mapping.simulation.routes import junctions_along, plan_route
from mapping.simulation.streets import LANE_WIDTH, Street, StreetNetwork
from mapping.simulation.terrain import Terrain
from mapping.simulation.trajectory import Motion, SpeedPlan, Stop, plan_motion

CYCLE_EDGE = 0.35  # metres inside the kerbside lane's right edge that cyclists ride
PLATOONS = {False: (0.25, (1, 5)), True: (0.6, (2, 7))}  # light, dense traffic: share of the oncoming vehicles
# that lead a platoon, and its (min, max + 1) size
GROUP_SHARE = 0.35  # walkers who walk with 1-3 others
LEAD_IN = 3.0  # metres a pedestrian's path starts before the point it is placed at
QUEUE_GAP = {False: (7.0, 20.0), True: (1.5, 5.0)}  # metres between bumpers at rest: light, dense traffic
LOOKAHEAD = 40.0  # seconds of motion planned past the drive for vehicles that others follow


def cycle_line(street: Street) -> float:
    """Offset of the line cyclists ride along, metres right of the centre line: just inside the road's lane edge."""
    return street.lanes * LANE_WIDTH - CYCLE_EDGE


def kerbside(street: Street) -> float:
    """Offset of the kerbside lane's centre, metres right of the centre line."""
    return street.lane_offset(street.lanes - 1)


class AgentFactory:
    """Builds agents for one drive; every candidate is checked against the ego and the agents accepted so far.
    `dense`: multi-lane stop-and-go traffic; `busy` scales the chance of companions in the ego lane."""

    def __init__(
        self,
        rng: np.random.Generator,
        network: StreetNetwork,
        terrain: Terrain,
        ego: EgoMotion,
        duration: float,
        dense: bool = False,
        busy: float = 1.0,
    ) -> None:
        self.rng = rng
        self.busy = busy
        self.network = network
        self.terrain = terrain
        self.ego = ego
        self.duration = duration
        self.dense = dense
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

    def _collides(self, trajectory, length: float, width: float) -> bool:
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
        s_override: np.ndarray | None = None,
        body: Body | None = None,
    ) -> Agent | None:
        """Plan, check and keep one agent (a fresh body of `kind` unless `body` is given) driving `plan` from
        `s_start`, or the arc lengths `s_override` at `self.times`; returns None when it collides or never moves
        during the drive."""
        if s_override is None:
            s, speed = plan_motion(path, plan, self.times, s_start)
        else:
            s, speed = s_override, np.gradient(s_override, self.times)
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

    def add_queue(
        self, path: Path, leader: Motion, kinds: list[str], behaviours: list[str], sign: int = -1, lead: bool = False
    ) -> None:
        """Vehicles one after another in a lane: each drives the motion of the one before `leader`'s way, 1-2.5 s
        later and a gap behind (`sign` -1; +1: ahead of the leader and earlier). With `lead`, the first vehicle
        drives `leader`'s motion itself; otherwise `leader` is the vehicle (the ego, say) the queue starts from."""
        lag = gap = 0.0
        length_before = 0.0 if lead else 4.5
        for k, (kind, behaviour) in enumerate(zip(kinds, behaviours, strict=True)):
            body = sample_body(self.rng, kind)
            length = body.dimensions[0]
            if k or not lead:
                lag += float(self.rng.uniform(1.0, 2.5))
                gap += (length_before + length) / 2 + float(self.rng.uniform(*QUEUE_GAP[self.dense]))
            length_before = length
            s = leader.s_at(self.times + sign * lag) + sign * gap
            if s.min() >= 0 and s.max() <= path.length:
                self.add(kind, behaviour, path, SpeedPlan(0.0), s_override=s, body=body)

    def _planned(self, path: Path, plan: SpeedPlan, s_start: float) -> Motion:
        """The motion of `plan` on `path` from `s_start`, planned `LOOKAHEAD` seconds past the drive."""
        times = np.arange(0.0, self.times[-1] + LOOKAHEAD, SAMPLE_DT)
        s, _ = plan_motion(path, plan, times, s_start)
        return Motion(times, s, plan.start_speed)

    def ego_time_for(self, s: float) -> float:
        return float(np.interp(s, self.ego.s, self.ego.times))

    def _traffic_kinds(self, count: int) -> list[str]:
        return [draw_kind(self.rng, TRAFFIC_MIX) for _ in range(count)]

    def add_ego_lane_companions(self) -> None:
        """Vehicles ahead of the ego (a queue of 1-3, in dense traffic 2-6) and behind it (1, dense 1-4), in its
        lane, stopping and going with it."""
        for sign in (1, -1):
            if not self.dense and self.rng.random() > 0.4 * self.busy:
                continue
            count = int(self.rng.integers(1, 4) if sign > 0 else 1) + (
                int(self.rng.integers(1, 4)) if self.dense else 0
            )
            kinds = ["car"] * count if sign > 0 else self._traffic_kinds(count)
            self.add_queue(self.ego.path, self.ego, kinds, ["lead" if sign > 0 else "follow"] * count, sign)

    def add_lane_queues(self, per_lane: int) -> None:
        """On a multi-lane start street, queues of 2-6 vehicles in each other lane of the ego's direction, each
        led by its own stop-and-go (stops at the junctions' stop lines) and near the ego during the drive."""
        first = self.ego.route.legs[0]
        street = self.network.streets[first.street]
        start = max(0.0, first.start - 150.0)  # room behind for the queues' tails
        for lane in range(street.lanes):
            if lane == self.ego.lane:
                continue
            s = np.arange(start, street.length, 0.25)
            path = Path.from_points(street.point(s, np.full(len(s), -street.lane_offset(lane))))
            for _ in range(per_lane):
                cruise = float(self.rng.uniform(6.0, 12.0))
                s_leader = float(self.ego.s_at(0.0)) + first.start - start + float(self.rng.uniform(10.0, 150.0))
                stops = tuple(
                    Stop(s_junction - 14.0, float(self.rng.uniform(2.0, 8.0)))
                    for _, s_junction, _ in junctions_along(path, self.network)
                    if s_junction - 14.0 > s_leader and self.rng.random() < 0.6
                )
                leader = self._planned(path, SpeedPlan(cruise, start_speed=cruise, stops=stops), s_leader)
                count = int(self.rng.integers(2, 7))
                self.add_queue(path, leader, self._traffic_kinds(count), ["alongside"] * count, lead=True)

    def add_oncoming(self, expected: float) -> None:
        """Vehicles (in any oncoming lane) and cyclists coming the other way along the ego's streets, meeting the
        ego during the drive, a Poisson number of them (`expected` on average); some lead a platoon that stops and
        goes behind them."""
        route = self.ego.route.reversed()
        lanes = max(self.network.streets[leg.street].lanes for leg in route.legs)
        paths: dict[object, Path] = {}

        def lane_path(lane: object, lateral: Callable[[Street], float]) -> Path:
            if lane not in paths:
                paths[lane] = route.path(lateral)
            return paths[lane]

        share, sizes = PLATOONS[self.dense]
        for _ in range(self.rng.poisson(expected)):
            cyclist = self.rng.random() < (0.2 if not self.dense else 0.05)
            if cyclist:
                path = lane_path("cycle", cycle_line)
            else:
                lane = int(self.rng.integers(lanes))
                path = lane_path(lane, lambda street, lane=lane: street.lane_offset(lane))
            meet = self.rng.uniform(-5.0, self.duration + 5.0)
            platoon = 0 if cyclist or self.rng.random() > share else int(self.rng.integers(*sizes))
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
            kinds = self._traffic_kinds(1 + platoon)
            self.add_queue(
                path, self._planned(path, plan, s_start), kinds, ["oncoming"] + ["queue"] * platoon, lead=True
            )

    def add_cyclists(self, expected: float) -> None:
        """Cyclists (a Poisson number of them, `expected` on average) riding ahead of the ego at the right edge of the
        kerbside lane, overtaken during the drive."""
        path = self.ego.route.path(cycle_line)
        count = int(self.rng.poisson(expected))
        for _ in range(count):
            passed = self.rng.uniform(0.2, 1.0) * self.duration
            cruise = self.rng.uniform(3.5, 6.5)
            s_start = float(self.ego.s_at(passed) - cruise * passed + self.rng.uniform(-5, 30))
            if s_start > 0:
                self.add("cyclist", "rides_ahead", path, SpeedPlan(cruise, start_speed=cruise), s_start)

    def junctions_on_route(self) -> list[tuple[object, float, int, int]]:
        """(junction, ego arc length there, the ego's street there, the other street) for the junctions the ego
        passes, the ego's street being the one it heads along."""
        out = []
        for junction, s, heading in junctions_along(self.ego.path, self.network):
            a, b = junction.streets
            along_a = abs(np.cos(self.network.streets[a].heading(np.array([junction.s[0]]))[0] - heading))
            along_b = abs(np.cos(self.network.streets[b].heading(np.array([junction.s[1]]))[0] - heading))
            out.append((junction, s, a, b) if along_a >= along_b else (junction, s, b, a))
        return out

    def add_cross_traffic(self, per_junction: float) -> None:
        """Vehicles (a Poisson number, `per_junction` on average) on the cross streets of the ego's junctions,
        passing near the time the ego gets there."""
        for junction, s_junction, _, cross in self.junctions_on_route():
            t_junction = self.ego_time_for(s_junction)
            if t_junction > self.duration + 8:
                continue
            street, s_cross = self.network.streets[cross], junction.arc_length(cross)
            for _ in range(self.rng.poisson(per_junction)):
                direction = int(self.rng.choice([-1, 1]))
                cruise = self.rng.uniform(6.0, 12.0)
                arrive = t_junction + self.rng.uniform(-6, 6)
                approach = max(15.0, cruise * max(arrive, 0.5))
                start = s_cross - direction * approach
                if not 0 <= start <= street.length:
                    continue
                route = plan_route(self.network, self.rng, cross, start, direction, 400.0, 0.3, approach + 1)
                lane = int(self.rng.integers(street.lanes))
                path = route.path(lambda st, lane=lane: st.lane_offset(lane))
                stops = (Stop(approach - 12.0, self.rng.uniform(1, 5)),) if self.rng.random() < 0.4 else ()
                self.add(
                    draw_kind(self.rng, TRAFFIC_MIX),
                    "cross",
                    path,
                    SpeedPlan(cruise, start_speed=cruise, stops=tuple(s for s in stops if s.s > 5)),
                )

    def add_parking_manoeuvres(self, spots: list[ParkingSpot], expected: float) -> None:
        """Cars that drive up and park in a free spot during the drive, and parked cars that pull out and leave: a
        Poisson number (`expected` on average) of each."""
        count = self.rng.poisson(expected)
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
            if leaving:
                path, _ = _pull_path(self.network.streets[spot.street], spot, 0.0, 160.0, 2.0, 14.0, True)
                plan = SpeedPlan(self.rng.uniform(6, 10), accel=1.2, start_delay=t_event)
                agent = self.add(kind, "leaves_spot", path, plan)
            else:
                cruise = self.rng.uniform(6, 9)
                approach = float(np.clip(cruise * t_event + cruise**2 / 5, 20, 150))
                path, at_spot = _pull_path(self.network.streets[spot.street], spot, -approach, 10.0, -14.0, -1.0, False)
                plan = SpeedPlan(cruise, start_speed=cruise, decel=2.0, stops=(Stop(at_spot, np.inf),))
                agent = self.add(kind, "parks", path, plan)
            if agent is not None and abs(ahead) < 150:
                used += 1

    def add_pedestrians(self, walkers: float, crossers_per_junction: float) -> None:
        """People walking along the ego's sidewalks (some standing first, some pausing) and crossing its streets at
        junctions along the cross streets' sidewalks, Poisson numbers of them with these means."""
        for _ in range(self.rng.poisson(walkers)):
            t = self.rng.uniform(0, self.duration)
            x, y, _ = self.ego.path.at(np.array([self.ego.s_at(t) + self.rng.uniform(-30, 90)]))
            place = self.network.locate(x, y)
            if place.street[0] < 0:
                continue
            street = self.network.streets[place.street[0]]
            side = self.rng.choice([-1.0, 1.0])
            direction = self.rng.choice([-1.0, 1.0])
            distance = self.rng.uniform(40, 120)
            s = np.clip(place.s[0] + direction * np.arange(-LEAD_IN, distance, 0.25), 0, street.length)
            d = np.full(len(s), side * (street.half_road + 0.65 * street.sidewalk))
            self._walker(Path.from_points(street.point(s, d)), "walks")
        for junction, s_junction, along, cross in self.junctions_on_route():
            if self.ego_time_for(s_junction) > self.duration + 10:
                continue
            self._crossers(junction, self.network.streets[along], cross, self.rng.poisson(crossers_per_junction))

    def _crossers(self, junction, along: Street, cross: int, count: int) -> None:
        """`count` pedestrians walking along a sidewalk of street `cross` over the street `along` at `junction`,
        some waiting at the kerb first."""
        street, s_cross = self.network.streets[cross], junction.arc_length(cross)
        sine = max(self.network.crossing_sine(junction), 0.5)
        heading = float(street.heading(np.array([s_cross]))[0])
        tangent = np.array([np.cos(heading), np.sin(heading)])
        for _ in range(count):
            side = self.rng.choice([-1.0, 1.0])
            through = street.point(np.array([s_cross]), np.array([side * (street.half_road + 0.5 * street.sidewalk)]))
            walk = tangent * self.rng.choice([-1.0, 1.0])
            before = (self.rng.uniform(3, 15) + along.half_road) / sine
            wait = (
                Stop(before - (along.half_road + 0.4) / sine, self.rng.uniform(0.5, 5))
                if self.rng.random() < 0.6
                else None
            )
            distance = before + along.half_road / sine + self.rng.uniform(5, 30)
            ends = through[0] + np.outer([-before - LEAD_IN, distance - before], walk)
            self._walker(Path.from_points(ends), "crosses_street", wait)

    def _walker(self, path: Path, behaviour: str, stop: Stop | None = None) -> None:
        """A pedestrian (or a group of 2-4 side by side and staggered) walking `path` from `LEAD_IN` metres along it;
        `stop` (arc length from there) makes them wait; each stays on sidewalks and roads."""
        distance = path.length - LEAD_IN
        if distance < 5:
            return
        stops = [Stop(stop.s + LEAD_IN, stop.dwell)] if stop is not None and stop.s > 0.5 else []
        if self.rng.random() < 0.25:
            stops.append(Stop(LEAD_IN + self.rng.uniform(2, distance - 2), self.rng.uniform(1, 4)))
        delay = self.rng.uniform(0.2, 0.6) * self.duration if self.rng.random() < 0.3 else 0.0
        speed = self.rng.uniform(1.0, 1.6)
        plan = SpeedPlan(
            speed, accel=1.0, decel=1.5, start_speed=0.0 if delay else speed, start_delay=delay, stops=tuple(stops)
        )
        members = 1 + (int(self.rng.integers(1, 4)) if self.rng.random() < GROUP_SHARE else 0)
        lateral = (np.arange(members) - (members - 1) / 2) * 0.75 + self.rng.uniform(-0.1, 0.1, members)
        shifts = self.rng.uniform(-0.6, 0.6, members) * (members > 1)
        for offset, shift in zip(lateral, shifts, strict=True):
            member = self._on_foot(Path.from_points(path.beside(path.s, offset)))
            if member is not None and LEAD_IN - shift >= 0:
                stops_shifted = tuple(Stop(s.s - shift, s.dwell) for s in plan.stops)
                self.add("pedestrian", behaviour, member, replace(plan, stops=stops_shifted), LEAD_IN - shift)

    def _on_foot(self, path: Path) -> Path | None:
        """`path` up to where it first leaves the sidewalks and roads, or None when that leaves under 5 m."""
        off = np.nonzero(self.network.locate(path.xy[:, 0], path.xy[:, 1]).back >= 0)[0]
        end = off[0] if len(off) else len(path.s)
        if end < 2 or path.s[end - 1] < LEAD_IN + 5:
            return None
        return Path(path.s[:end], path.xy[:end], path.heading[:end])


def _pull_path(
    street: Street, spot: ParkingSpot, u_from: float, u_to: float, ramp_from: float, ramp_to: float, leaving: bool
) -> tuple[Path, float]:
    """The path of a car leaving (`leaving`) or pulling into the parking `spot` along `street`, from `u_from` to
    `u_to` metres past the spot in the direction of travel, blending between the parking lane and the kerbside
    lane from `ramp_from` to `ramp_to` metres; and the path's arc length at the spot."""
    u = np.arange(u_from, u_to + 0.125, 0.25)
    blend = smoothstep((u - ramp_from) / (ramp_to - ramp_from))
    start, end = (street.parking_offset, kerbside(street)) if leaving else (kerbside(street), street.parking_offset)
    travel = -spot.side
    s = spot.s + travel * u
    inside = (s >= 0) & (s <= street.length)
    points = street.point(s[inside], spot.side * (start + (end - start) * blend[inside]))
    at_spot = float(np.linalg.norm(np.diff(points[u[inside] <= 0], axis=0), axis=1).sum())
    return Path.from_points(points), at_spot
