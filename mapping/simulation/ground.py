"""Rough ground: the centimetre-scale relief that real roads, pavements and verges have.

`ground_texture(rng, x, y, surface)` returns height offsets (metres) for ground-mesh vertices at (x, y)
(arrays of one shape, metres, world frame), given each vertex's surface kind (`ROAD`, `WALK`, `GRASS`):
per-vertex roughness (asphalt grain and wear, paving, tufts), patches (repaired asphalt and sunken paving
a metre or several across, raised or lowered by about a centimetre) and potholes on roads (a few cm deep,
0.3-0.9 m across). Only the static mesh carries it: agents and street furniture stand on the smooth
`Terrain.surface`, a few centimetres off at most.
"""

import numpy as np
from scipy.spatial import cKDTree

ROAD, WALK, GRASS = 0, 1, 2
ROUGHNESS = np.array([0.014, 0.010, 0.035])  # metres: per-vertex std by surface kind
PATCH_CELL = 3.0  # metres between the lattice points of the patch field
PATCH_STD = np.array([0.010, 0.008, 0.025])  # metres: patch field std by surface kind
POTHOLES_PER_M2 = 1 / 250.0  # on roads
POTHOLE_DEPTH = (0.02, 0.07)  # metres
POTHOLE_RADIUS = (0.15, 0.45)  # metres


def ground_texture(rng: np.random.Generator, x: np.ndarray, y: np.ndarray, surface: np.ndarray) -> np.ndarray:
    """Height offsets (same shape as `x`) metres: roughness, patches and, on roads, potholes."""
    x, y = np.asarray(x, dtype=np.float64), np.asarray(y, dtype=np.float64)
    offset = rng.normal(0.0, 1.0, x.shape) * ROUGHNESS[surface]
    offset += _lattice_noise(rng, x, y) * PATCH_STD[surface]
    road = surface == ROAD
    area = np.ptp(x) * np.ptp(y) * road.mean() if x.size else 0.0
    count = rng.poisson(area * POTHOLES_PER_M2)
    road_xy = np.stack([x[road], y[road]], axis=1)
    if count and len(road_xy):
        centres = road_xy[rng.integers(0, len(road_xy), count)] + rng.uniform(-0.5, 0.5, (count, 2))
        radii = rng.uniform(*POTHOLE_RADIUS, count)
        depths = rng.uniform(*POTHOLE_DEPTH, count)
        tree = cKDTree(road_xy)
        dent = np.zeros(len(road_xy))
        for centre, radius, depth in zip(centres, radii, depths, strict=True):
            inside = np.asarray(tree.query_ball_point(centre, radius), dtype=np.int64)
            d = np.linalg.norm(road_xy[inside] - centre, axis=1)
            dent[inside] = np.minimum(dent[inside], -depth * (1 - (d / radius) ** 2))
        offset[road] += dent
    return offset


def _lattice_noise(rng: np.random.Generator, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Smooth noise of about unit variance: normal values on a `PATCH_CELL` lattice, bilinearly interpolated."""
    gx, gy = x / PATCH_CELL, y / PATCH_CELL
    x0, y0 = np.floor(gx.min()), np.floor(gy.min())
    ix, iy = (gx - x0).astype(np.int64), (gy - y0).astype(np.int64)
    fx, fy = gx - x0 - ix, gy - y0 - iy
    lattice = rng.normal(0.0, 1.0, (ix.max() + 2, iy.max() + 2))
    return (
        lattice[ix, iy] * (1 - fx) * (1 - fy)
        + lattice[ix + 1, iy] * fx * (1 - fy)
        + lattice[ix, iy + 1] * (1 - fx) * fy
        + lattice[ix + 1, iy + 1] * fx * fy
    ) * 1.5
