"""A tiny synthetic sensor for long-drive tests: one ring of beams at random ranges, driving straight."""

from collections.abc import Iterator

import numpy as np


def ring_drive(
    n_scans: int, n_beams: int, ranges: tuple[float, float], heights: tuple[float, float], step: float, seed: int
) -> Iterator[tuple[int, np.ndarray, np.ndarray]]:
    """Yield (scan index from 1, sensor position (3,), world points (n_beams,3)) along +x, `step` metres a scan."""
    rng = np.random.default_rng(seed)
    angles = np.linspace(0, 2 * np.pi, n_beams, endpoint=False)
    for scan in range(1, n_scans + 1):
        center = np.array([step * scan, 0.0, 0.0])
        r = rng.uniform(*ranges, n_beams)
        ring = np.stack([r * np.cos(angles), r * np.sin(angles), rng.uniform(*heights, n_beams)], 1)
        yield scan, center, center + ring


def assert_plateau(counts: dict[int, int], sizes: dict[int, int]) -> None:
    """Count after 1000 scans within 10 % of the count after 300, bytes at most doubled."""
    assert abs(counts[1000] - counts[300]) < 0.1 * counts[300]
    assert sizes[1000] <= 2 * sizes[300]
