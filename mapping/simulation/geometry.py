"""Small vectorised geometry helpers shared by the simulator: rotations and smooth steps."""

import numpy as np


def rotation_matrices(yaw: np.ndarray, pitch: np.ndarray | None = None, roll: np.ndarray | None = None) -> np.ndarray:
    """(K,3,3) rotations Rz(yaw) @ Ry(pitch) @ Rx(roll) for (K,) angles in radians (x forward, z up)."""
    yaw = np.atleast_1d(np.asarray(yaw, dtype=np.float64))
    pitch = np.zeros_like(yaw) if pitch is None else np.broadcast_to(np.asarray(pitch, dtype=np.float64), yaw.shape)
    roll = np.zeros_like(yaw) if roll is None else np.broadcast_to(np.asarray(roll, dtype=np.float64), yaw.shape)
    cy, sy, cp, sp, cr, sr = np.cos(yaw), np.sin(yaw), np.cos(pitch), np.sin(pitch), np.cos(roll), np.sin(roll)
    rotation = np.empty(yaw.shape + (3, 3))
    rotation[..., 0, 0] = cy * cp
    rotation[..., 0, 1] = cy * sp * sr - sy * cr
    rotation[..., 0, 2] = cy * sp * cr + sy * sr
    rotation[..., 1, 0] = sy * cp
    rotation[..., 1, 1] = sy * sp * sr + cy * cr
    rotation[..., 1, 2] = sy * sp * cr - cy * sr
    rotation[..., 2, 0] = -sp
    rotation[..., 2, 1] = cp * sr
    rotation[..., 2, 2] = cp * cr
    return rotation


def poses_from(position: np.ndarray, yaw: np.ndarray, pitch: np.ndarray, roll: np.ndarray) -> np.ndarray:
    """(K,4,4) homogeneous poses from (K,3) positions and (K,) yaw, pitch, roll."""
    poses = np.tile(np.eye(4), (len(position), 1, 1))
    poses[:, :3, :3] = rotation_matrices(yaw, pitch, roll)
    poses[:, :3, 3] = position
    return poses


def smoothstep(x: np.ndarray) -> np.ndarray:
    """0 below 0, 1 above 1, C1-smooth in between."""
    x = np.clip(x, 0.0, 1.0)
    return x * x * (3.0 - 2.0 * x)
