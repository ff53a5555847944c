"""Street helpers for the simulator's tests: a hand-made network, and what lies over the driving lanes."""

import numpy as np

from mapping.simulation.paths import Path
from mapping.simulation.streets import LANE_WIDTH, Street, StreetNetwork

LANE_BAND = (0.3, 3.3)  # metres above the road: cars' height, below tree crowns (3.4 m) and lamp arms


def crossroads(parking: bool = True) -> StreetNetwork:
    """Two straight streets crossing at the origin, 1 km long: along x (with `parking`, a 1.5 m verge) and along y
    (no parking)."""
    along_x = Street(Path.from_pieces(np.array([-500.0, 0.0]), 0.0, np.array([1000.0]), np.zeros(1)), parking, 4.0, 1.5)
    along_y = Street(Path.from_pieces(np.array([0.0, -500.0]), np.pi / 2, np.array([1000.0]), np.zeros(1)), False, 3.5)
    return StreetNetwork([along_x, along_y])


def in_lanes(world, points: np.ndarray, margin: float = 0.25) -> np.ndarray:
    """Points (N,3) of a world over a driving lane (`margin` metres inside its outer edge), in the car-height band."""
    place = world.network.locate(points[:, 0], points[:, 1])
    lanes = np.array([street.lanes for street in world.network.streets] + [0])[place.street]
    height = points[:, 2] - world.terrain.hills(points[:, 0], points[:, 1])
    band = (height > LANE_BAND[0]) & (height < LANE_BAND[1])
    return band & (np.abs(place.d) < lanes * LANE_WIDTH - margin)
