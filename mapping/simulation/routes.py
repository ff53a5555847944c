"""Drives through the street network: legs along streets joined by turns at junctions, and their lane paths.

A leg runs along one street, with (+1) or against (-1) its arc length; consecutive legs meet at a junction
where the route turns. A lane path keeps a given offset right of the centre line of each leg (traffic keeps
right) and rounds each turn with a curve of about `LEFT_TURN_RADIUS` or `RIGHT_TURN_RADIUS`.
"""

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from mapping.simulation.paths import SAMPLE_SPACING, Path, bezier
from mapping.simulation.streets import Street, StreetNetwork

LEFT_TURN_RADIUS = 9.0  # metres, lane centre
RIGHT_TURN_RADIUS = 5.0
CORNER_CLEARANCE = 0.5  # metres between a right-turning path and the kerb corner inside the turn
MAX_TURN = np.deg2rad(150.0)  # sharper turns (U-turns) are not taken


@dataclass(frozen=True)
class Leg:
    street: int
    direction: int  # +1 along the street's arc length, -1 against it
    start: float  # arc length on the street where the leg begins, metres
    end: float


@dataclass
class Route:
    """A drive through `network`: legs along streets, each turn at the junction where two legs meet."""

    network: StreetNetwork
    legs: list[Leg]

    def reversed(self) -> "Route":
        """The same streets driven the other way."""
        return Route(self.network, [Leg(leg.street, -leg.direction, leg.end, leg.start) for leg in self.legs[::-1]])

    def path(self, lateral: Callable[[Street], float]) -> Path:
        """The path `lateral(street)` metres right of each leg's centre line (in its direction of travel), turns
        rounded."""
        streets = self.network.streets
        cuts = [(0.0, 0.0)] * len(self.legs)  # metres cut from each leg's start and end for the turns
        joins = []
        for k, (a, b) in enumerate(zip(self.legs[:-1], self.legs[1:], strict=True)):
            join, cut_a, cut_b = _turn(
                streets[a.street], a, lateral(streets[a.street]), streets[b.street], b, lateral(streets[b.street])
            )
            joins.append(join)
            cuts[k] = (cuts[k][0], cut_a)
            cuts[k + 1] = (cut_b, cuts[k + 1][1])
        pieces = []
        for k, leg in enumerate(self.legs):
            street = streets[leg.street]
            start, end = leg.start + leg.direction * cuts[k][0], leg.end - leg.direction * cuts[k][1]
            count = max(2, int(np.ceil(abs(end - start) / SAMPLE_SPACING)) + 1)
            s = np.linspace(start, end, count)
            pieces.append(street.point(s, np.full(count, -leg.direction * lateral(street))))
            if k < len(joins):
                pieces.append(joins[k])
        return Path.from_points(np.concatenate(pieces))


def _travel(street: Street, leg: Leg, s: float, lateral: float) -> tuple[np.ndarray, np.ndarray]:
    """(point, unit direction of travel) on `leg`'s lane at arc length `s` of its street."""
    heading = float(street.heading(np.array([s]))[0]) + (np.pi if leg.direction < 0 else 0.0)
    point = street.point(np.array([s]), np.array([-leg.direction * lateral]))[0]
    return point, np.array([np.cos(heading), np.sin(heading)])


def _turn(
    a_street: Street, a: Leg, a_lateral: float, b_street: Street, b: Leg, b_lateral: float
) -> tuple[np.ndarray, float, float]:
    """The curve from leg `a`'s lane into leg `b`'s at their junction, and the metres cut from the end of `a` and
    the start of `b` (along their streets) to make room for it."""
    p, u = _travel(a_street, a, a.end, a_lateral)
    q, v = _travel(b_street, b, b.start, b_lateral)
    cross = u[0] * v[1] - u[1] * v[0]
    turn = float(np.arctan2(cross, u @ v))
    # where the two lane lines meet: p + along_a u = q + along_b v
    along_a = ((q - p)[0] * v[1] - (q - p)[1] * v[0]) / cross
    along_b = ((q - p)[0] * u[1] - (q - p)[1] * u[0]) / cross
    radius = LEFT_TURN_RADIUS
    if turn < 0:  # tighter where the kerb corner inside the turn is close: the path stays CORNER_CLEARANCE off it
        s = np.cos(turn / 2)  # sine of half the corner's angle
        margin = min(a_street.half_road - a_lateral, b_street.half_road - b_lateral)
        radius = float(np.clip((margin - CORNER_CLEARANCE * s) / (1 - s), 1.0, RIGHT_TURN_RADIUS))
    tangent = radius * np.tan(abs(turn) / 2)
    cut_a, cut_b = tangent - along_a, tangent + along_b
    start, _ = _travel(a_street, a, a.end - a.direction * cut_a, a_lateral)
    end, _ = _travel(b_street, b, b.start + b.direction * cut_b, b_lateral)
    handle = 4 / 3 * np.tan(abs(turn) / 4) * radius
    return bezier(start, u, end, v, handle)[1:-1], cut_a, cut_b


def plan_route(
    network: StreetNetwork,
    rng: np.random.Generator,
    street: int,
    s: float,
    direction: int,
    length: float,
    turn_probability: float,
    first_turn_after: float = 0.0,
) -> Route:
    """A drive of `length` metres from arc length `s` of `street` in `direction`: at each junction it goes straight
    or, with `turn_probability` once `first_turn_after` metres are behind it, turns into another street (one that
    leads on for the rest of the drive); it turns where its street ends and stops where it cannot go on."""
    legs, start, travelled = [], s, 0.0
    while True:
        current = network.streets[street]
        end_of_street = current.length if direction > 0 else 0.0
        ahead = [(abs(sj - s), junction) for sj, junction in network.junctions_of(street) if (sj - s) * direction > 5]
        distance, junction = min(ahead, key=lambda item: item[0]) if ahead else (np.inf, None)
        left = length - travelled
        if junction is None or distance >= left:
            legs.append(Leg(street, direction, start, s + direction * min(left, abs(end_of_street - s))))
            return Route(network, legs)
        travelled += distance
        s += direction * distance
        arms = _arms(network, junction, street, direction, length - travelled)
        straight = abs(end_of_street - s) > 10
        if arms and (not straight or (travelled >= first_turn_after and rng.random() < turn_probability)):
            legs.append(Leg(street, direction, start, s))
            street, s, direction = arms[int(rng.integers(len(arms)))]
            start = s
        elif not straight:
            legs.append(Leg(street, direction, start, s))
            return Route(network, legs)


def _arms(network: StreetNetwork, junction, street: int, direction: int, needed: float) -> list[tuple[int, float, int]]:
    """(street, arc length, direction) of the ways out of `junction` into its other street that lead on for
    `needed` metres and turn by less than `MAX_TURN` from travelling `direction` along `street`."""
    other, s_other = junction.other(street)
    heading = float(network.streets[street].heading(np.array([junction.arc_length(street)]))[0])
    heading += np.pi if direction < 0 else 0.0
    out = []
    for way in (1, -1):
        room = network.streets[other].length - s_other if way > 0 else s_other
        out_heading = float(network.streets[other].heading(np.array([s_other]))[0]) + (np.pi if way < 0 else 0.0)
        turn = abs((out_heading - heading + np.pi) % (2 * np.pi) - np.pi)
        if room >= needed and turn < MAX_TURN:
            out.append((other, s_other, way))
    return out


def junctions_along(path: Path, network: StreetNetwork, within: float = 12.0) -> list[tuple[object, float, float]]:
    """(junction, arc length, heading) where `path` passes within `within` metres of a junction, in path order."""
    out = []
    for junction in network.junctions:
        distance = np.linalg.norm(path.xy - junction.centre, axis=1)
        index = int(np.argmin(distance))
        if distance[index] < within:
            out.append((junction, float(path.s[index]), float(path.heading[index])))
    return sorted(out, key=lambda item: item[1])
