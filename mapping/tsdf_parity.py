"""Compare our TSDF with a reference one (vdbfusion's golden fixtures): voxel agreement figures."""

from collections.abc import Mapping

import numpy as np

from mapping.tsdf import TSDFVolume
from mapping.tsdf.kernels import pack_keys

Voxels = tuple[np.ndarray, np.ndarray, np.ndarray]


def integrate_case(case: Mapping, threads: int | None = None) -> TSDFVolume:
    """Integrate a parity case (points (N,3), scan_ends (S,), origins (S,3), voxel_size, sdf_trunc,
    space_carving: see tools/vdbfusion_parity.py) scan by scan, in order, with the numba backend
    (threads: see TSDFVolume)."""
    volume = TSDFVolume(
        float(case["voxel_size"]), float(case["sdf_trunc"]), bool(case["space_carving"]), threads=threads
    )
    start = 0
    for end, origin in zip(case["scan_ends"], case["origins"], strict=True):
        volume.integrate(case["points"][start:end], origin)
        start = int(end)
    return volume


def compare_voxels(ours: Voxels, reference: Voxels) -> dict[str, float]:
    """Agreement of two voxel sets (ijk (V,3), tsdf (V,) metres, weight (V,)).

    shared = |common voxels| / |voxels in either|; tsdf and weight differences over the common voxels.
    """
    keys_a, keys_b = pack_keys(ours[0]), pack_keys(reference[0])
    common, ia, ib = np.intersect1d(keys_a, keys_b, assume_unique=True, return_indices=True)
    union = len(keys_a) + len(keys_b) - len(common)
    tsdf_diff = np.abs(ours[1][ia].astype(np.float64) - reference[1][ib])
    return {
        "voxels_ours": int(len(keys_a)),
        "voxels_reference": int(len(keys_b)),
        "shared": len(common) / max(union, 1),
        "tsdf_abs_diff_mean_m": float(tsdf_diff.mean()) if len(common) else 0.0,
        "tsdf_abs_diff_max_m": float(tsdf_diff.max()) if len(common) else 0.0,
        "weight_mismatch": float(np.mean(ours[2][ia] != reference[2][ib])) if len(common) else 0.0,
    }
