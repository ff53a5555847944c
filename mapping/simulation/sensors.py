"""LiDAR models: when each ray fires within a sweep and where it points, plus range limits and noise.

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

    @property
    def spinning(self) -> bool:
        return self.columns > 0

    def firing(self, scan_index: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        """Ray groups of one sweep: times (G,) seconds in [0, period) and directions (G,B,3)."""
        if self.spinning:
            return self._spinning(rng)
        return self._livox(scan_index)

    def _spinning(self, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        fraction = np.arange(self.columns) / self.columns
        times = fraction * self.period
        azimuth = np.pi - 2 * np.pi * fraction - rng.uniform(0, 2 * np.pi / self.columns)
        elevation = np.deg2rad(np.asarray(self.elevations_deg))
        cos_el = np.cos(elevation)
        directions = np.stack(
            [
                np.cos(azimuth)[:, None] * cos_el,
                np.sin(azimuth)[:, None] * cos_el,
                np.broadcast_to(np.sin(elevation), (self.columns, len(elevation))),
            ],
            axis=-1,
        )
        return times, directions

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


SENSORS: dict[str, Sensor] = {
    "hdl64": Sensor(
        "hdl64",
        0.1,
        1.73,
        2.5,
        120.0,
        0.02,
        0.03,
        elevations_deg=tuple(np.round(np.concatenate([np.linspace(2.0, -8.33, 32), np.linspace(-8.83, -24.9, 32)]), 4)),
        columns=2083,
    ),
    "vlp32": Sensor(
        "vlp32",
        0.05,
        1.84,
        1.0,
        80.0,
        0.02,
        0.03,
        elevations_deg=tuple(np.round(np.linspace(10.67, -30.67, 32), 4)),
        columns=1084,
    ),
    "os1-128": Sensor(
        "os1-128",
        0.1,
        1.80,
        0.8,
        120.0,
        0.03,
        0.02,
        elevations_deg=tuple(np.round(np.linspace(22.5, -22.5, 128), 4)),
        columns=1024,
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
    ),
}
