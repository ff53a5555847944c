"""LiDAR models: when each ray fires within a sweep and where it points, plus range limits and noise.

A real unit is not the data sheet: `Sensor.calibrate(rng)` draws one unit's per-laser elevation and
azimuth errors (HDL-64E lasers are not evenly spaced) and each shot adds a small jitter on top; lasers
sit at their own heights above the sensor origin (`emitter_heights`), so near points of one ring spread
in elevation as on KITTI.

A sensor fires groups of rays: spinning sensors fire one column of beams at a time (G columns, B beams),
Livox sensors fire one shot (mid-40) or six simultaneous channels (Avia) at a time along a
non-repetitive pattern that continues from scan to scan. Directions are unit vectors in the sensor
frame (x forward, y left, z up); times are seconds from the start of the sweep.
"""

from dataclasses import dataclass

import numpy as np

CHANNEL_SPREAD = 0.08  # Livox multi-channel: tracks spread over this share of the half field of view


@dataclass(frozen=True)
class Sensor:
    name: str
    period: float  # seconds a scan (sweep) lasts
    mount_height: float  # metres above the road
    min_range: float
    max_range: float
    range_noise: float  # standard deviation, metres
    dropout: float  # fraction of returns lost at random
    elevations_deg: tuple[float, ...] = ()  # spinning: beam elevations, top first
    columns: int = 0  # spinning: firings a revolution
    points_per_second: int = 0  # Livox
    channels: int = 1  # Livox: rays fired together
    fov_deg: tuple[float, float] = (0.0, 0.0)  # Livox: (horizontal, vertical) full field of view
    frequencies_hz: tuple[float, ...] = ()  # Livox: rotation rates of the pattern's terms (sign = sense)
    amplitudes: tuple[float, ...] = ()  # Livox: the terms' share of the deflection (sum 1)
    circular: bool = False  # Livox: circular field of view (mid-40) instead of azimuth x elevation
    emitter_heights: tuple[float, ...] = ()  # spinning: metres each laser sits above the sensor origin (B,)
    elevation_error_deg: float = 0.0  # std of a unit's per-laser elevation error
    azimuth_error_deg: float = 0.0  # std of a unit's per-laser azimuth error
    jitter_deg: float = 0.0  # std of each shot's direction error (both angles)
    noise_per_metre: float = 0.0  # range noise std growth, metres per metre of range
    near_field: float = 1.0  # metres: returns from closer than this fade (transmitter/receiver parallax)
    divergence: float = 0.002  # radians: beam footprint, grows range noise at grazing incidence, mixes edge pixels
    ego_body: tuple[float, float, float, float] = (4.6, 1.8, 0.3, -0.2)  # carrier car: length, width, roof depth
    # below the sensor origin, x of its centre (metres, sensor frame)
    intensity_model: str = "kitti"  # "kitti": uncalibrated [0, 1] like KITTI; "reflectivity": Ouster's reflectivity/255

    @property
    def spinning(self) -> bool:
        return self.columns > 0

    def calibrate(self, rng: np.random.Generator) -> "Calibration":
        """One unit of this model: per-laser elevation and azimuth errors (radians) drawn from `rng`."""
        beams = len(self.elevations_deg) if self.spinning else self.channels
        return Calibration(
            rng.normal(0, np.deg2rad(self.elevation_error_deg), beams),
            rng.normal(0, np.deg2rad(self.azimuth_error_deg), beams),
            np.deg2rad(self.jitter_deg),
        )

    def emitters(self) -> np.ndarray:
        """(B,3) position of each laser in the sensor frame, metres (spinning: above the origin; Livox: at it)."""
        beams = len(self.elevations_deg) if self.spinning else self.channels
        heights = np.asarray(self.emitter_heights) if self.emitter_heights else np.zeros(beams)
        return np.column_stack([np.zeros(beams), np.zeros(beams), heights])

    def firing(
        self, scan_index: int, rng: np.random.Generator, calibration: "Calibration | None" = None
    ) -> tuple[np.ndarray, np.ndarray]:
        """Ray groups of one sweep: times (G,) seconds in [0, period) and directions (G,B,3).

        Without `calibration` the directions are the data sheet's; with it they carry the unit's per-laser
        errors and a fresh per-shot jitter from `rng`.
        """
        times, directions = self._spinning(rng, calibration) if self.spinning else self._livox(scan_index)
        if calibration is not None and not self.spinning:
            directions = calibration.perturbed(directions, rng)
        return times, directions

    def _spinning(self, rng: np.random.Generator, calibration: "Calibration | None") -> tuple[np.ndarray, np.ndarray]:
        fraction = np.arange(self.columns) / self.columns
        times = fraction * self.period
        azimuth = np.pi - 2 * np.pi * fraction - rng.uniform(0, 2 * np.pi / self.columns)
        elevation = np.deg2rad(np.asarray(self.elevations_deg))
        azimuth = np.broadcast_to(azimuth[:, None], (self.columns, len(elevation)))
        elevation = np.broadcast_to(elevation, azimuth.shape)
        if calibration is not None:
            azimuth, elevation = calibration.angles(azimuth, elevation, rng)
        return times, _unit(azimuth, elevation)

    def _livox(self, scan_index: int) -> tuple[np.ndarray, np.ndarray]:
        shots = int(round(self.points_per_second * self.period / self.channels))
        times = np.arange(shots) * (self.period / shots)
        pattern_time = scan_index * self.period + times[:, None]
        deflection = sum(
            a * np.exp(2j * np.pi * f * pattern_time) for a, f in zip(self.amplitudes, self.frequencies_hz, strict=True)
        )
        if self.channels > 1:
            # the channels' lasers sit side by side: parallel tracks, offset across the pattern
            track = 1j * CHANNEL_SPREAD * (np.arange(self.channels) / (self.channels - 1) * 2 - 1)
            deflection = (1 - CHANNEL_SPREAD) * deflection + track[None, :]
        half_h, half_v = np.deg2rad(self.fov_deg[0]) / 2, np.deg2rad(self.fov_deg[1]) / 2
        if self.circular:
            off_axis = np.abs(deflection) * half_h
            around = np.angle(deflection)
            directions = np.stack(
                [np.cos(off_axis), np.sin(off_axis) * np.cos(around), np.sin(off_axis) * np.sin(around)], axis=-1
            )
        else:
            azimuth, elevation = deflection.real * half_h, deflection.imag * half_v
            directions = np.stack(
                [np.cos(elevation) * np.cos(azimuth), np.cos(elevation) * np.sin(azimuth), np.sin(elevation)], axis=-1
            )
        return times, directions


def _unit(azimuth: np.ndarray, elevation: np.ndarray) -> np.ndarray:
    """Unit vectors (...,3) for azimuth and elevation angles (...) in radians."""
    cos_el = np.cos(elevation)
    return np.stack([np.cos(azimuth) * cos_el, np.sin(azimuth) * cos_el, np.sin(elevation)], axis=-1)


@dataclass(frozen=True)
class Calibration:
    """One unit's per-laser angle errors: elevation (B,) and azimuth (B,) radians, and the per-shot jitter std
    (radians)."""

    elevation_error: np.ndarray
    azimuth_error: np.ndarray
    jitter: float

    def angles(
        self, azimuth: np.ndarray, elevation: np.ndarray, rng: np.random.Generator
    ) -> tuple[np.ndarray, np.ndarray]:
        """(G,B) azimuth and elevation with the unit's errors and a fresh jitter added."""
        shape = azimuth.shape
        return (
            azimuth + self.azimuth_error + rng.normal(0, self.jitter, shape),
            elevation + self.elevation_error + rng.normal(0, self.jitter, shape),
        )

    def perturbed(self, directions: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """(G,B,3) unit directions turned by the unit's errors and the jitter."""
        azimuth = np.arctan2(directions[..., 1], directions[..., 0])
        elevation = np.arcsin(np.clip(directions[..., 2], -1, 1))
        return _unit(*self.angles(azimuth, elevation, rng))


def _blocks(*blocks: tuple[float, float, int]) -> tuple[float, ...]:
    """Values over beams, block by block: (first, last, count) spaced linearly."""
    return tuple(np.round(np.concatenate([np.linspace(a, b, n) for a, b, n in blocks]), 4))


SENSORS: dict[str, Sensor] = {
    "hdl64": Sensor(
        "hdl64",
        0.1,
        1.73,
        1.0,
        120.0,
        0.012,
        0.02,
        elevations_deg=_blocks((2.0, -8.33, 32), (-8.83, -24.9, 32)),
        columns=2083,
        emitter_heights=_blocks((0.209, 0.197, 32), (0.126, 0.105, 32)),
        elevation_error_deg=0.04,
        azimuth_error_deg=0.3,
        jitter_deg=0.02,
        noise_per_metre=0.0002,
        divergence=0.002,
        near_field=1.2,
        ego_body=(4.5, 1.8, 0.3, -0.25),
    ),
    "vlp32": Sensor(
        "vlp32",
        0.05,
        1.84,
        1.0,
        80.0,
        0.015,
        0.02,
        elevations_deg=_blocks((10.67, -30.67, 32)),
        columns=1084,
        emitter_heights=_blocks((0.04, 0.04, 32)),
        elevation_error_deg=0.05,
        azimuth_error_deg=0.2,
        jitter_deg=0.02,
        noise_per_metre=0.0002,
        divergence=0.003,
        near_field=1.2,
        ego_body=(4.6, 1.8, 0.35, -0.3),
    ),
    "os1-128": Sensor(
        "os1-128",
        0.1,
        1.80,
        0.8,
        120.0,
        0.005,  # the real OS1-128's floor is 0.66 cm rough in 2 x 2 m cells, so its noise is below that
        0.02,
        elevations_deg=_blocks((21.0, -21.6, 128)),
        columns=1024,
        emitter_heights=_blocks((0.036, 0.036, 128)),
        elevation_error_deg=0.012,
        azimuth_error_deg=0.05,
        jitter_deg=0.01,
        noise_per_metre=0.0002,
        divergence=0.0015,
        near_field=1.2,
        ego_body=(4.6, 1.8, 0.35, -0.3),
        intensity_model="reflectivity",
    ),
    "livox-mid40": Sensor(
        "livox-mid40",
        0.1,
        1.60,
        1.0,
        200.0,
        0.02,
        0.01,
        points_per_second=100_000,
        fov_deg=(38.4, 38.4),
        frequencies_hz=(61.3, -97.9),
        amplitudes=(0.5, 0.5),
        circular=True,
        jitter_deg=0.01,
        noise_per_metre=0.0001,
        ego_body=(4.6, 1.8, 0.3, -2.5),
    ),
    "livox-avia": Sensor(
        "livox-avia",
        0.1,
        1.60,
        1.0,
        190.0,
        0.02,
        0.01,
        points_per_second=240_000,
        channels=6,
        fov_deg=(70.4, 77.2),
        frequencies_hz=(53.1, -127.3, 211.9),
        amplitudes=(0.5, 0.3, 0.2),
        jitter_deg=0.01,
        noise_per_metre=0.0001,
        ego_body=(4.6, 1.8, 0.3, -2.5),
    ),
}
