"""TSDF integration speed and memory: our numba kernel with 1 and 2 threads, and the real vdbfusion.

    python -m benchmarks.bench_tsdf --drive SIM_ROOT [--scans 100]     # a simulated drive
    python -m benchmarks.bench_tsdf                                   # 22 real KITTI city scans

--drive reads a SemanticKITTI sequence (`mosmap simulate` output, poses.txt + calib.txt); without it
the 22 real KITTI city scans (MOSMAP_DATA) are registered with mosmap's odometry. Voxel 0.1 m,
truncation 0.3 m, no space carving (VDBFusion's KITTI settings). vdbfusion runs in the Python 3.10
venv of tools/setup_vdbfusion_venv.sh (MOSMAP_VDB_VENV) as a subprocess on the same inputs saved to
npz; without that venv only ours is measured. Reports medians over --repeats interleaved runs of
points per second and peak RSS growth during integration for each thread count (what
mapping.tsdf.volume.DEFAULT_THREADS is chosen by), the ratio to vdbfusion, and whether the results agree:
voxels shared, mean |tsdf difference| and the Chamfer distance of the meshes.
"""

import argparse
import json
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np
import trimesh

from mapping.mesh_metrics import chamfer_distance
from mapping.tsdf import TSDFVolume
from tools import parity

VOXEL_M, TRUNC_M, MIN_WEIGHT = 0.1, 0.3, 0.0
THREADS = (1, 2)
KITTI_CITY = parity.DATA / "kitti_city_22"


def time_ours(case: dict, threads: int) -> tuple[float, float, TSDFVolume]:
    """One integration of the case: seconds, peak RSS growth (MiB) and the volume."""
    parity.reset_peak_rss()
    rss_before = parity.rss_kib("VmRSS")
    start = time.perf_counter()
    volume = parity.integrate_case(case, threads=threads)
    seconds = time.perf_counter() - start
    return seconds, (parity.rss_kib("VmHWM") - rss_before) / 1024, volume


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--drive", type=Path, help="SemanticKITTI root (sequences/00) of a simulated drive")
    parser.add_argument("--scans", type=int, default=100)
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    if args.drive:
        scans, source = parity.sequence_scans(args.drive, args.scans), f"simulated drive {args.drive}"
    else:
        scans = parity.kiss_icp_scans(sorted((KITTI_CITY / "velodyne").glob("*.bin")))
        source = "22 real KITTI city scans, KISS-ICP poses"
    with tempfile.TemporaryDirectory() as tmp:
        case_path = Path(tmp) / "case.npz"
        parity.save_case(case_path, scans, VOXEL_M, TRUNC_M, False, (MIN_WEIGHT,), source)
        case = dict(np.load(case_path))
        n_points = int(case["scan_ends"][-1])
        for threads in THREADS:  # load (or compile) each thread count's kernels before timing
            TSDFVolume(VOXEL_M, TRUNC_M, threads=threads).integrate(case["points"][:1000], case["origins"][0])
        with_vdbfusion = parity.VDB_PYTHON.exists()
        # Interleaved runs, so that load from other processes affects every contender alike.
        vdb_runs, ours = [], {threads: [] for threads in THREADS}
        for r in range(args.repeats):
            if with_vdbfusion and r == args.repeats - 1:
                vdb_runs.append(parity.vdbfusion_reference(case_path, Path(tmp) / "vdb_last"))
            elif with_vdbfusion:
                vdb_runs.append(parity.run_vdbfusion(case_path, Path(tmp) / f"vdb{r}"))
            for threads in THREADS:
                seconds, mib, volume = time_ours(case, threads)
                ours[threads].append((seconds, mib))
                del volume
        volume = parity.integrate_case(case)
        start = time.perf_counter()
        ours_mesh = volume.extract_mesh(MIN_WEIGHT)
        mesh_s = time.perf_counter() - start
        agreement = {}
        if with_vdbfusion:
            reference = vdb_runs[-1]
            agreement = parity.compare_voxels(
                volume.voxels(), (reference["ijk"], reference["tsdf"], reference["weight"])
            )
            vertices, faces = reference["meshes"][0]["vertices"], reference["meshes"][0]["faces"]
            vdb_mesh = trimesh.Trimesh(vertices, faces, process=False)
            agreement["mesh_chamfer_m"] = chamfer_distance(ours_mesh, vdb_mesh)
            agreement["mesh_faces_ours"], agreement["mesh_faces_vdbfusion"] = len(ours_mesh.faces), len(vdb_mesh.faces)

    contenders = {}
    if vdb_runs:
        contenders["vdbfusion"] = (
            statistics.median(r["integrate_s"] for r in vdb_runs),
            statistics.median(r["peak_rss_growth_mib"] for r in vdb_runs),
        )
    for threads, runs in ours.items():
        contenders[f"ours_{threads}_thread"] = (
            statistics.median(r[0] for r in runs),
            statistics.median(r[1] for r in runs),
        )
    vdb_s = contenders.get("vdbfusion", (float("nan"),))[0]
    result = {
        "source": source,
        "scans": len(scans),
        "points": n_points,
        "voxel_m": VOXEL_M,
        "trunc_m": TRUNC_M,
        "repeats": args.repeats,
        "blocks": volume.n_blocks,
        "mesh_s_ours": mesh_s,
        **{
            name: {
                "integrate_s_median": s,
                "points_per_s": n_points / s,
                "peak_rss_growth_mib": mib,
                "speedup_vs_vdbfusion": vdb_s / s,
            }
            for name, (s, mib) in contenders.items()
        },
        "agreement": agreement,
    }
    print(json.dumps(result, indent=2))
    print(
        f"\n{source}: {len(scans)} scans, {n_points / 1e6:.2f} M points, voxel {VOXEL_M} m, trunc {TRUNC_M} m, "
        f"median of {args.repeats}"
    )
    print(
        f"{'contender':16s} {'integrate s':>11s} {'M points/s':>10s} {'peak RSS growth MiB':>20s} {'vs vdbfusion':>12s}"
    )
    for name in contenders:
        r = result[name]
        print(
            f"{name:16s} {r['integrate_s_median']:11.3f} {r['points_per_s'] / 1e6:10.2f} "
            f"{r['peak_rss_growth_mib']:20.0f} {r['speedup_vs_vdbfusion']:11.2f}x"
        )
    if agreement:
        print(
            f"voxels shared {100 * agreement['shared']:.4f} %, mean |tsdf diff| "
            f"{agreement['tsdf_abs_diff_mean_m']:.1e} m, mesh Chamfer {agreement['mesh_chamfer_m'] * 1e3:.4f} mm"
        )
    else:
        print(f"vdbfusion not measured: no {parity.VDB_PYTHON} (set MOSMAP_VDB_VENV)")


if __name__ == "__main__":
    main()
