"""Planar paths sampled by arc length (metres, radians, world xy): built from points, from pieces of constant
curvature or as smooth joins, and moved rigidly."""

from dataclasses import dataclass

import numpy as np

SAMPLE_SPACING = 0.25


@dataclass
class Path:
    """A planar path sampled every ~0.25 m: s (M,) arc length, xy (M,2), heading (M,) unwrapped radians."""

    s: np.ndarray
    xy: np.ndarray
    heading: np.ndarray

    @staticmethod
    def from_points(points: np.ndarray) -> "Path":
        """The polyline through `points` (K,2), densified to `SAMPLE_SPACING`, repeated points dropped."""
        points = densify(np.asarray(points, dtype=np.float64))
        steps = np.linalg.norm(np.diff(points, axis=0), axis=1)
        points = points[np.concatenate([[True], steps > 1e-9])]
        s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(points, axis=0), axis=1))])
        delta = np.diff(points, axis=0)
        heading = np.unwrap(np.arctan2(delta[:, 1], delta[:, 0]))
        return Path(s, points, np.concatenate([heading, heading[-1:]]))

    @staticmethod
    def from_pieces(start: np.ndarray, heading: float, lengths: np.ndarray, curvatures: np.ndarray) -> "Path":
        """Pieces of constant curvature (1/metres, positive turning left) of `lengths` metres, one after the other,
        from `start` (2,) heading `heading` radians; exact arcs, sampled every `SAMPLE_SPACING`."""
        bounds = np.concatenate([[0.0], np.cumsum(lengths)])
        s = np.append(np.arange(0.0, bounds[-1], SAMPLE_SPACING), bounds[-1])
        piece = np.clip(np.searchsorted(bounds, s, side="right") - 1, 0, len(lengths) - 1)
        curvature = np.asarray(curvatures, dtype=np.float64)
        turn_before = np.concatenate([[0.0], np.cumsum(curvature * lengths)])[piece]
        angle = heading + turn_before + curvature[piece] * (s - bounds[piece])
        step_angle = (angle[:-1] + angle[1:]) / 2  # exact chord direction of an arc
        chord = np.diff(s) * np.sinc(np.diff(angle) / (2 * np.pi))  # chord length of an arc of that turn
        xy = np.asarray(start, dtype=np.float64) + np.concatenate(
            [[[0.0, 0.0]], np.cumsum(chord[:, None] * np.stack([np.cos(step_angle), np.sin(step_angle)], 1), 0)]
        )
        return Path(s, xy, angle)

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

    def beside(self, s: np.ndarray, left: np.ndarray) -> np.ndarray:
        """(N,2) points `left` metres left of the path (negative: right) at arc lengths `s`."""
        x, y, heading = self.at(np.asarray(s, dtype=np.float64))
        return np.stack([x - left * np.sin(heading), y + left * np.cos(heading)], axis=-1)

    def curvature(self) -> np.ndarray:
        """(M,) absolute curvature, 1/metres."""
        return np.abs(np.gradient(self.heading, self.s))

    def transformed(self, angle: float, shift: np.ndarray) -> "Path":
        """This path turned by `angle` radians about the origin, then moved by `shift` (2,) metres."""
        c, s = np.cos(angle), np.sin(angle)
        return Path(self.s, self.xy @ np.array([[c, s], [-s, c]]) + shift, self.heading + angle)


def densify(points: np.ndarray) -> np.ndarray:
    """The polyline `points` (K,2) with extra points on every leg, at most `SAMPLE_SPACING` apart."""
    legs = np.diff(points, axis=0)
    counts = np.maximum(1, np.ceil(np.linalg.norm(legs, axis=1) / SAMPLE_SPACING).astype(np.int64))
    leg = np.repeat(np.arange(len(legs)), counts)
    step = np.arange(len(leg)) - np.repeat(np.cumsum(counts) - counts, counts) + 1
    return np.concatenate([points[:1], points[leg] + legs[leg] * (step / counts[leg])[:, None]])


def bezier(start: np.ndarray, start_dir: np.ndarray, end: np.ndarray, end_dir: np.ndarray, handle: float) -> np.ndarray:
    """(K,2) points of the cubic Bezier curve from `start` leaving along unit `start_dir` to `end` arriving along
    unit `end_dir`, control points `handle` metres along the tangents, about `SAMPLE_SPACING` apart."""
    control = np.array([start, start + handle * start_dir, end - handle * end_dir, end])
    count = max(4, int(np.ceil((2 * handle + np.linalg.norm(end - start)) / SAMPLE_SPACING)))
    u = np.linspace(0.0, 1.0, count)[:, None]
    weights = np.concatenate([(1 - u) ** 3, 3 * u * (1 - u) ** 2, 3 * u**2 * (1 - u), u**3], axis=1)
    return weights @ control
