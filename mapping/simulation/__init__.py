"""Synthetic labelled LiDAR drives: procedural streets, moving and parked agents, ray-cast sensor sweeps.

`simulate(out, sensor, scans, seed)` writes a SemanticKITTI sequence with per-point labels and times,
true poses, the static ground-truth mesh and the agents' trajectories (see `mapping.simulation.drive`).
"""

from mapping.simulation.drive import simulate
from mapping.simulation.sensors import SENSORS, Sensor

__all__ = ["SENSORS", "Sensor", "simulate"]
