"""Scan statistics that tell a simulated LiDAR scan from a real one, computed the same way for both.

Every function takes one scan as `points` (N,4) float: x, y, z metres in the sensor frame (x forward,
z up) and intensity in [0, 1], in the order the file holds them. `scan_statistics` returns one flat dict
of floats a scan; `bench_realism.py` takes medians over scans and prints them against the real folders.

Rings (one laser's points) come from the point order, as real spinning LiDARs write them: a ring ends
where the azimuth wraps back past the ring's first point. Files that are not written ring by ring fall
back to splitting the elevations at their `beams - 1` widest gaps.
"""

import numpy as np
from scipy import ndimage
from scipy.spatial import cKDTree

GROUND_DISTANCE = 0.25  # metres from the RANSAC plane that count as ground
CELL = 2.0  # metres: ground roughness cells
ISOLATED_RANGE, ISOLATED_RADIUS, ISOLATED_NEIGHBOURS = 20.0, 0.3, 3
CLUSTER_RANGE, CLUSTER_VOXEL, CLUSTER_MIN_POINTS = 40.0, 0.25, 20
CAR_RANGE = (7.0, 13.0)
CAR_BOX = ((3.0, 6.0), (1.3, 2.5), (1.0, 2.3))  # (min, max) length, width, height of a car-like cluster
EGO_RADIUS = 2.0
LONG_RUN = 5  # range-image columns: empty runs at least this long count as long


def ground_plane(xyz: np.ndarray, rng: np.random.Generator, hypotheses: int = 200) -> np.ndarray:
    """Boolean (N,) mask of points within GROUND_DISTANCE of the dominant near-horizontal plane (RANSAC, refined)."""
    rng_xy = np.hypot(xyz[:, 0], xyz[:, 1])
    candidates = np.nonzero((rng_xy > 3) & (rng_xy < 40) & (xyz[:, 2] < 0))[0]
    sample = xyz[rng.choice(candidates, min(len(candidates), 6000), replace=False)]
    triples = sample[rng.integers(0, len(sample), (hypotheses, 3))]
    normals = np.cross(triples[:, 1] - triples[:, 0], triples[:, 2] - triples[:, 0])
    norm = np.linalg.norm(normals, axis=1)
    valid = norm > 1e-9
    normals = normals[valid] / norm[valid, None]
    normals *= np.sign(normals[:, 2:3] + 1e-12)
    offsets = -np.einsum("ki,ki->k", normals, triples[valid, 0])
    flat = normals[:, 2] > 0.9
    counts = (np.abs(sample @ normals[flat].T + offsets[flat]) < GROUND_DISTANCE).sum(axis=0)
    best = np.argmax(counts)
    normal, offset = normals[flat][best], offsets[flat][best]
    inliers = np.abs(xyz @ normal + offset) < GROUND_DISTANCE
    near = inliers & (rng_xy < 40)
    design = np.column_stack([xyz[near, 0], xyz[near, 1], np.ones(near.sum())])
    a, b, c = np.linalg.lstsq(design, xyz[near, 2], rcond=None)[0]
    return np.abs(xyz[:, 2] - (a * xyz[:, 0] + b * xyz[:, 1] + c)) / np.sqrt(1 + a * a + b * b) < GROUND_DISTANCE


def ground_roughness(ground_xyz: np.ndarray) -> float:
    """Median over 2 x 2 m cells (>= 20 points, within 30 m) of the std of heights about each cell's own plane,
    metres."""
    near = ground_xyz[np.hypot(ground_xyz[:, 0], ground_xyz[:, 1]) < 30]
    cell = np.floor(near[:, :2] / CELL).astype(np.int64)
    _, inverse, counts = np.unique(cell, axis=0, return_inverse=True, return_counts=True)
    order = np.argsort(inverse, kind="stable")
    bounds = np.concatenate([[0], np.cumsum(counts)])
    spreads = []
    for k in np.nonzero(counts >= 20)[0]:
        pts = near[order[bounds[k] : bounds[k + 1]]]
        design = np.column_stack([pts[:, 0], pts[:, 1], np.ones(len(pts))])
        residual = pts[:, 2] - design @ np.linalg.lstsq(design, pts[:, 2], rcond=None)[0]
        spreads.append(residual.std())
    return float(np.median(spreads)) if spreads else float("nan")


def isolated_share(xyz: np.ndarray, ground: np.ndarray) -> float:
    """Share of all points that are non-ground, within 20 m, with fewer than 3 other points within 0.3 m."""
    candidates = xyz[~ground & (np.linalg.norm(xyz, axis=1) < ISOLATED_RANGE)]
    if not len(candidates):
        return 0.0
    neighbours = cKDTree(xyz).query_ball_point(candidates, ISOLATED_RADIUS, return_length=True) - 1
    return float((neighbours < ISOLATED_NEIGHBOURS).sum() / len(xyz))


def clusters(xyz: np.ndarray, ground: np.ndarray) -> list[np.ndarray]:
    """Non-ground points within 40 m grouped by 26-connected occupied 0.25 m voxels; clusters of >= 20 points,
    each as an (M,3) array."""
    keep = ~ground & (np.hypot(xyz[:, 0], xyz[:, 1]) < CLUSTER_RANGE) & (xyz[:, 2] < 4.0)
    pts = xyz[keep]
    if not len(pts):
        return []
    voxel = np.floor(pts / CLUSTER_VOXEL).astype(np.int64)
    voxel -= voxel.min(axis=0)
    grid = np.zeros(voxel.max(axis=0) + 1, dtype=bool)
    grid[tuple(voxel.T)] = True
    labelled, _ = ndimage.label(grid, structure=np.ones((3, 3, 3)))
    label = labelled[tuple(voxel.T)]
    order = np.argsort(label, kind="stable")
    ids, starts, counts = np.unique(label[order], return_index=True, return_counts=True)
    return [pts[order[s : s + c]] for s, c in zip(starts, counts, strict=True) if c >= CLUSTER_MIN_POINTS]


def box_dimensions(cluster: np.ndarray) -> tuple[float, float, float]:
    """(length, width, height) metres of a cluster's box aligned with its principal horizontal axis."""
    xy = cluster[:, :2] - cluster[:, :2].mean(axis=0)
    _, vectors = np.linalg.eigh(xy.T @ xy)
    along = xy @ vectors
    extent = np.ptp(along, axis=0)
    return float(extent.max()), float(extent.min()), float(np.ptp(cluster[:, 2]))


def car_like(cluster: np.ndarray) -> bool:
    """A cluster whose box has a car's dimensions and whose centre is 7-13 m away."""
    distance = np.hypot(*cluster[:, :2].mean(axis=0))
    dims = box_dimensions(cluster)
    return CAR_RANGE[0] <= distance <= CAR_RANGE[1] and all(
        low <= d <= high for d, (low, high) in zip(dims, CAR_BOX, strict=True)
    )


def rings_of(xyz: np.ndarray, beams: int) -> np.ndarray:
    """(N,) ring index of each point: from the point order where that gives `beams` rings, else from elevation gaps."""
    azimuth = np.degrees(np.arctan2(xyz[:, 1], xyz[:, 0]))
    step = (np.diff(azimuth) + 180) % 360 - 180
    progress = (np.sign(np.median(step)) * (azimuth - azimuth[0])) % 360
    wraps = np.nonzero(np.diff(progress) < -180)[0] + 1
    starts = [0]
    for index in wraps:
        if index - starts[-1] >= 100:
            starts.append(index)
    if len(starts) == beams:
        ring = np.zeros(len(xyz), dtype=np.int64)
        ring[np.asarray(starts[1:])] = 1
        return np.cumsum(ring)
    elevation = np.arctan2(xyz[:, 2], np.hypot(xyz[:, 0], xyz[:, 1]))
    order = np.argsort(-elevation)
    gaps = np.argsort(-np.diff(-elevation[order]))[: beams - 1]
    ring_sorted = np.zeros(len(xyz), dtype=np.int64)
    ring_sorted[np.sort(gaps) + 1] = 1
    ring = np.empty(len(xyz), dtype=np.int64)
    ring[order] = np.cumsum(ring_sorted)
    return ring


def range_image_statistics(xyz: np.ndarray, beams: int, columns: int) -> dict[str, float]:
    """Empty share of the (ring, azimuth column) image, mean length of empty runs along a ring and the share of
    empty pixels in runs of `LONG_RUN` or more (single empty pixels are independent losses or azimuth aliasing,
    long runs dark paint, glass, sky), ring geometry (degrees)."""
    ring = rings_of(xyz, beams)
    azimuth = np.arctan2(xyz[:, 1], xyz[:, 0])
    column = np.clip(((azimuth + np.pi) / (2 * np.pi) * columns).astype(np.int64), 0, columns - 1)
    image = np.zeros((ring.max() + 1, columns), dtype=bool)
    image[ring, column] = True
    empty = ~image
    edges = np.diff(np.pad(empty.astype(np.int8), ((0, 0), (1, 1))), axis=1)
    runs = (np.nonzero(edges == -1)[1] - np.nonzero(edges == 1)[1]) if empty.any() else np.zeros(1)
    distance = np.linalg.norm(xyz, axis=1)
    elevation = np.degrees(np.arcsin(np.clip(xyz[:, 2] / np.maximum(distance, 1e-9), -1, 1)))
    far = distance > 15
    centres = np.array(
        [
            np.median(elevation[(ring == k) & far])
            if ((ring == k) & far).sum() > 20
            else np.median(elevation[ring == k])
            for k in range(ring.max() + 1)
        ]
    )
    spread = [elevation[ring == k].std() for k in range(ring.max() + 1)]
    return {
        "empty_pixels": float(empty.mean()),
        "empty_run_length": float(np.mean(runs)),
        "empty_in_long_runs": float(runs[runs >= LONG_RUN].sum() / max(runs.sum(), 1)),
        "ring_spacing_std_deg": float(np.std(np.diff(np.sort(centres)))),
        "ring_elevation_spread_deg": float(np.median(spread)),
    }


def scan_statistics(points: np.ndarray, beams: int, columns: int, rng: np.random.Generator) -> dict[str, float]:
    """All statistics of one scan (see the module docstring); fractions in [0, 1], lengths in metres, angles in
    degrees."""
    points = np.asarray(points, dtype=np.float64)
    points = points[np.linalg.norm(points[:, :3], axis=1) > 0.1]
    xyz, intensity = points[:, :3], points[:, 3]
    distance = np.linalg.norm(xyz, axis=1)
    ground = ground_plane(xyz, rng)
    groups = clusters(xyz, ground)
    small = [c for c in groups if max(np.ptp(c, axis=0)) < 1.0]
    cars = [len(c) for c in groups if car_like(c)]
    elevation = np.degrees(np.arcsin(np.clip(xyz[:, 2] / np.maximum(distance, 1e-9), -1, 1)))
    road_near = ground & (distance > 5) & (distance < 15)
    road_far = ground & (distance > 30) & (distance < 50)
    stats = {
        "points": float(len(xyz)),
        "ground_fraction": float(ground.mean()),
        "ground_roughness_cm": 100 * ground_roughness(xyz[ground]),
        "isolated_share": isolated_share(xyz, ground),
        "clusters_40m": float(len(groups)),
        "small_clusters_40m": float(len(small)),
        "car_points_7_13m": float(np.median(cars)) if cars else float("nan"),
        "ego_returns": float((distance < EGO_RADIUS).mean()),
        "elevation_top_deg": float(np.percentile(elevation, 99.9)),
        "elevation_bottom_deg": float(np.percentile(elevation, 0.1)),
        "road_intensity": float(np.median(intensity[ground])),
        "road_intensity_far_to_near": float(np.median(intensity[road_far]) / max(np.median(intensity[road_near]), 1e-6))
        if road_far.sum() > 50 and road_near.any()
        else float("nan"),
        "bright_share": float((intensity > 0.8).mean()),
    }
    if beams:
        stats.update(range_image_statistics(xyz, beams, columns))
    return stats


def moving_statistics(points: np.ndarray, labels: np.ndarray) -> dict[str, float]:
    """Share of a scan's points labelled moving (SemanticKITTI 251-259), and the share of those within 8 m."""
    semantic = labels & 0xFFFF
    moving = (semantic >= 251) & (semantic <= 259)
    near = np.linalg.norm(points[:, :3], axis=1) < 8
    return {
        "moving_share": float(moving.mean()),
        "moving_within_8m": float((moving & near).sum() / max(moving.sum(), 1)),
    }
