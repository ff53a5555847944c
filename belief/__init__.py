"""Volumetric belief: a voxel hash of log-odds fused with a binary Bayes filter (numpy + numba)."""
