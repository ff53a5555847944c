"""Motion along a path: a speed plan with acceleration limits and stops, sampled on a uniform time grid.

The plan is a forward-backward pass on the arc-length grid (accelerate at most `accel`, brake at most
`decel`, slow down in curves for a lateral acceleration of `lateral_accel`), with stops where the mover
waits `dwell` seconds (infinite: it parks there).
"""

from dataclasses import dataclass, field

import numpy as np

from mapping.simulation.paths import Path

PLAN_STEP = 0.5


@dataclass(frozen=True)
class Stop:
    s: float  # arc length of the stop, metres
    dwell: float  # seconds standing still; np.inf parks for good


@dataclass(frozen=True)
class SpeedPlan:
    cruise: float | np.ndarray  # m/s, scalar or (M,) on the path's samples
    accel: float = 1.5
    decel: float = 2.5
    lateral_accel: float = 2.0
    start_speed: float = 0.0
    start_delay: float = 0.0  # seconds at rest before moving off
    stops: tuple[Stop, ...] = field(default_factory=tuple)


def _segment_speeds(limit: np.ndarray, ds: np.ndarray, v_first: float, accel: float, decel: float) -> np.ndarray:
    """Speeds (m/s) on a segment's grid that start at `v_first`, respect `limit` and end at rest."""
    speed = limit.copy()
    speed[0] = min(v_first, limit[0])
    for i in range(len(speed) - 1):
        speed[i + 1] = min(speed[i + 1], np.sqrt(speed[i] ** 2 + 2 * accel * ds[i]))
    speed[-1] = 0.0
    for i in range(len(speed) - 2, -1, -1):
        speed[i] = min(speed[i], np.sqrt(speed[i + 1] ** 2 + 2 * decel * ds[i]))
    return speed


def plan_motion(path: Path, plan: SpeedPlan, times: np.ndarray, s_start: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """Arc length (metres) and speed (m/s) at `times` (seconds) for a mover starting at `s_start` at time 0."""
    grid = np.append(np.arange(s_start, path.length, PLAN_STEP), path.length)
    cruise = np.broadcast_to(np.interp(grid, path.s, np.broadcast_to(plan.cruise, path.s.shape)), grid.shape)
    curvature = np.interp(grid, path.s, path.curvature())
    limit = np.minimum(cruise, np.sqrt(plan.lateral_accel / np.maximum(curvature, 1e-6)))
    stops = sorted((stop for stop in plan.stops if s_start < stop.s <= path.length), key=lambda stop: stop.s)
    table_t, table_s, table_v = [0.0], [s_start], [0.0 if plan.start_delay > 0 else plan.start_speed]
    clock = 0.0
    if plan.start_delay > 0:
        clock = plan.start_delay
        table_t.append(clock), table_s.append(s_start), table_v.append(0.0)
    begin, v_first = 0, table_v[-1]
    boundaries = [(int(np.searchsorted(grid, stop.s)), stop.dwell) for stop in stops] + [(len(grid) - 1, np.inf)]
    for end, dwell in boundaries:
        if end <= begin:
            continue
        ds = np.diff(grid[begin : end + 1])
        v = _segment_speeds(limit[begin : end + 1], ds, v_first, plan.accel, plan.decel)
        step_t = 2 * ds / np.maximum(v[:-1] + v[1:], 1e-9)
        table_t.extend(clock + np.cumsum(step_t)), table_s.extend(grid[begin + 1 : end + 1]), table_v.extend(v[1:])
        clock = table_t[-1]
        if not np.isfinite(dwell):
            break
        clock += dwell
        table_t.append(clock), table_s.append(grid[end]), table_v.append(0.0)
        begin, v_first = end, 0.0
    table_t, table_s, table_v = np.array(table_t), np.array(table_s), np.array(table_v)
    return np.interp(times, table_t, table_s), np.interp(times, table_t, table_v)


@dataclass
class Motion:
    """A mover's arc length along its path over time: `s` (K,) metres at `times` (K,) seconds, extrapolated
    before `times[0]` at `start_speed` m/s (so others can follow it with a lag)."""

    times: np.ndarray
    s: np.ndarray
    start_speed: float

    def s_at(self, t: np.ndarray) -> np.ndarray:
        t = np.asarray(t, dtype=np.float64)
        before = self.s[0] + self.start_speed * (t - self.times[0])
        return np.where(t < self.times[0], before, np.interp(t, self.times, self.s))


@dataclass
class Trajectory:
    """A rigid body's pose sampled every `dt` seconds from time `t0`: position (K,3), yaw/pitch/roll (K,),
    speed (K,)."""

    t0: float
    dt: float
    position: np.ndarray
    yaw: np.ndarray
    pitch: np.ndarray
    roll: np.ndarray
    speed: np.ndarray
    distance: np.ndarray  # (K,) metres travelled, drives the pedestrians' gait

    def rounded(self) -> "Trajectory":
        """Values rounded to 0.1 mm / 1 microradian, so a JSON copy reproduces them exactly."""
        r4, r6 = (lambda a: np.round(a, 4)), (lambda a: np.round(a, 6))
        return Trajectory(
            self.t0,
            self.dt,
            r4(self.position),
            r6(self.yaw),
            r6(self.pitch),
            r6(self.roll),
            r4(self.speed),
            r4(self.distance),
        )

    def _weights(self, times: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        position = np.clip((np.asarray(times, dtype=np.float64) - self.t0) / self.dt, 0, len(self.yaw) - 1 - 1e-9)
        index = position.astype(np.int64)
        return index, position - index

    def sample(self, times: np.ndarray) -> dict[str, np.ndarray]:
        """Linear interpolation at `times` (seconds) of every field; clamped outside the sampled span."""
        index, frac = self._weights(times)
        out = {}
        for name in ("yaw", "pitch", "roll", "speed", "distance"):
            values = getattr(self, name)
            out[name] = values[index] * (1 - frac) + values[index + 1] * frac
        out["position"] = self.position[index] * (1 - frac)[:, None] + self.position[index + 1] * frac[:, None]
        return out

    def to_json(self) -> dict:
        return {
            "t0": self.t0,
            "dt": self.dt,
            "x": self.position[:, 0].tolist(),
            "y": self.position[:, 1].tolist(),
            "z": self.position[:, 2].tolist(),
            "yaw": self.yaw.tolist(),
            "pitch": self.pitch.tolist(),
            "roll": self.roll.tolist(),
            "speed": self.speed.tolist(),
            "distance": self.distance.tolist(),
        }

    @staticmethod
    def from_json(data: dict) -> "Trajectory":
        position = np.stack([np.asarray(data[k], dtype=np.float64) for k in ("x", "y", "z")], axis=1)
        fields = {k: np.asarray(data[k], dtype=np.float64) for k in ("yaw", "pitch", "roll", "speed", "distance")}
        return Trajectory(float(data["t0"]), float(data["dt"]), position, **fields)
