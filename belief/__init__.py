"""Volumetric belief: a voxel hash of log-odds fused with a binary Bayes filter (numpy + numba)."""

from belief.volumetric_belief import VolumetricBelief

__all__ = ["VolumetricBelief"]
