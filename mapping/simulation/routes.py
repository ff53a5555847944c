"""Paths on the street grid: lane-centre polylines through junctions with rounded corners, by arc length."""

from dataclasses import dataclass

import numpy as np

from mapping.simulation.streets import StreetGrid

SAMPLE_SPACING = 0.25
LEFT_TURN_RADIUS = 9.0  # metres, lane centre
RIGHT_TURN_RADIUS = 5.0


@dataclass
class Path:
    """A planar path sampled every ~0.25 m: s (M,) arc length, xy (M,2), heading (M,) unwrapped radians."""

    s: np.ndarray
    xy: np.ndarray
    heading: np.ndarray

    @staticmethod
    def from_points(points: np.ndarray) -> "Path":
        points = np.asarray(points, dtype=np.float64)
        steps = np.linalg.norm(np.diff(points, axis=0), axis=1)
        keep = np.concatenate([[True], steps > 1e-9])
        points = points[keep]
        s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(points, axis=0), axis=1))])
        delta = np.diff(points, axis=0)
        heading = np.unwrap(np.arctan2(delta[:, 1], delta[:, 0]))
        return Path(s, points, np.concatenate([heading, heading[-1:]]))

    @staticmethod
    def from_polyline(
        corners: np.ndarray, radius: float = LEFT_TURN_RADIUS, right_radius: float = RIGHT_TURN_RADIUS
    ) -> "Path":
        """Straight legs between `corners` (K,2), each corner replaced by a circular arc (metres; right
        turns tighter)."""
        corners = np.asarray(corners, dtype=np.float64)
        points = [corners[0]]
        for a, b, c in zip(corners[:-2], corners[1:-1], corners[2:], strict=True):
            u1 = (b - a) / np.linalg.norm(b - a)
            u2 = (c - b) / np.linalg.norm(c - b)
            turn = np.arctan2(u1[0] * u2[1] - u1[1] * u2[0], u1 @ u2)
            if abs(turn) < 1e-6:
                points.append(b)
                continue
            r = min(
                radius if turn > 0 else right_radius,
                0.45 * min(np.linalg.norm(b - a), np.linalg.norm(c - b)) / np.tan(abs(turn) / 2),
            )
            tangent = r * np.tan(abs(turn) / 2)
            start = b - u1 * tangent
            normal = np.sign(turn) * np.array([-u1[1], u1[0]])
            centre = start + normal * r
            angles = np.linspace(0, turn, max(4, int(abs(turn) * r / SAMPLE_SPACING)))
            offset = start - centre
            cos, sin = np.cos(angles), np.sin(angles)
            points.extend(
                np.stack(
                    [centre[0] + cos * offset[0] - sin * offset[1], centre[1] + sin * offset[0] + cos * offset[1]],
                    axis=1,
                )
            )
        points.append(corners[-1])
        return Path.from_points(_densify(np.array(points)))

    @property
    def length(self) -> float:
        return float(self.s[-1])

    def at(self, s: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(x, y, heading) at arc lengths `s` (clamped to the path)."""
        return (
            np.interp(s, self.s, self.xy[:, 0]),
            np.interp(s, self.s, self.xy[:, 1]),
            np.interp(s, self.s, self.heading),
        )

    def curvature(self) -> np.ndarray:
        """(M,) absolute curvature, 1/metres."""
        return np.abs(np.gradient(self.heading, self.s))


def _densify(points: np.ndarray) -> np.ndarray:
    out = [points[:1]]
    for a, b in zip(points[:-1], points[1:], strict=True):
        count = max(1, int(np.ceil(np.linalg.norm(b - a) / SAMPLE_SPACING)))
        out.append(a + (b - a) * (np.arange(1, count + 1) / count)[:, None])
    return np.concatenate(out)


def _left(heading: np.ndarray) -> np.ndarray:
    return np.array([-heading[1], heading[0]])


def grid_route(
    grid: StreetGrid,
    rng: np.random.Generator,
    start: np.ndarray,
    heading: np.ndarray,
    length: float,
    turn_probability: float = 0.45,
    first_turn_after: float = 0.0,
) -> list[np.ndarray]:
    """Centre-line waypoints of a drive along the grid from `start` (on a centre line) in direction
    `heading` (unit, axis-aligned).

    At each junction it goes straight or turns left or right; the route ends after `length` metres.
    """
    position = np.asarray(start, dtype=np.float64)
    heading = np.asarray(heading, dtype=np.float64)
    waypoints = [position.copy()]
    travelled = 0.0
    while True:
        axis = 0 if abs(heading[0]) > 0.5 else 1
        direction = np.sign(heading[axis])
        cross = np.array([s.offset for s in grid.streets(1 - axis)])
        ahead = cross[(cross - position[axis]) * direction > 5.0]
        distance = np.min(np.abs(ahead - position[axis])) if len(ahead) else np.inf
        if travelled + distance >= length:
            waypoints.append(position + heading * (length - travelled))
            return waypoints
        travelled += distance
        position = position + heading * distance
        if travelled >= first_turn_after and rng.random() < turn_probability:
            waypoints.append(position.copy())
            heading = _left(heading) * (1 if rng.random() < 0.5 else -1)


def lane_corners(waypoints: list[np.ndarray], lateral: float) -> np.ndarray:
    """Corners of the line `lateral` metres right of centre-line waypoints with axis-aligned legs."""
    points = np.asarray(waypoints, dtype=np.float64)
    directions = np.diff(points, axis=0)
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    rights = np.stack([directions[:, 1], -directions[:, 0]], axis=1)
    corners = [points[0] + rights[0] * lateral]
    for k in range(1, len(points) - 1):
        same = np.allclose(rights[k - 1], rights[k])
        corners.append(points[k] + lateral * (rights[k - 1] if same else rights[k - 1] + rights[k]))
    corners.append(points[-1] + rights[-1] * lateral)
    return np.array(corners)


def junctions_along(path: Path, grid: StreetGrid, within: float = 4.0) -> list[tuple[np.ndarray, float, float]]:
    """(junction centre (2,), arc length, heading) where `path` passes within `within` metres of a
    junction, in path order."""
    out = []
    for x_street in grid.x_streets:
        for y_street in grid.y_streets:
            centre = np.array([y_street.offset, x_street.offset])
            distance = np.linalg.norm(path.xy - centre, axis=1)
            index = int(np.argmin(distance))
            if distance[index] < within:
                out.append((centre, float(path.s[index]), float(path.heading[index])))
    return sorted(out, key=lambda item: item[1])
