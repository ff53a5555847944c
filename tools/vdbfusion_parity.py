"""Golden fixtures from the real vdbfusion, so CI checks our TSDF kernel against it without installing it.

vdbfusion 0.1.6 installs only on Python <= 3.10 with numpy < 2 and its wheels cannot hand their grids to
Python, so this tool runs under three interpreters (tools/setup_vdbfusion_venv.sh makes the other two;
tools/parity.py says which environment variables name them). From the repository root:

  python -m tools.vdbfusion_parity fixtures [--out DIR]          project venv: build inputs, drive the
                                                                 others, write DIR/<case>.npz, print parity
  VDB_PY -m tools.vdbfusion_parity reference IN.npz OUT/         Python 3.10 venv: integrate with vdbfusion,
                                                                 write OUT/grids.vdb, OUT/mesh_<m>.npz,
                                                                 OUT/timing.json
  SYS_PY -m tools.vdbfusion_parity read-vdb GRIDS.vdb OUT.npz    python3 + python3-openvdb: grids -> arrays

Inputs (a case = a list of scans with sensor origins, world metres): three real KITTI odometry 00 scans
with KISS-ICP poses, with and without space carving, and a simulated drive.
Every scene is shifted by an offset that is no multiple of the voxel size, keeping points off grid planes.
Top-level imports are numpy and the standard library only: each interpreter imports what its part needs.
"""

import argparse
import json
import tempfile
import time
from pathlib import Path

import numpy as np

from tools.parity import (
    DATA,
    ROOT,
    case_scans,
    compare_voxels,
    integrate_case,
    kiss_icp_scans,
    reset_peak_rss,
    rss_kib,
    save_case,
    sequence_scans,
    vdbfusion_reference,
)

FIXTURES = ROOT / "tests" / "fixtures" / "vdbfusion"
SCENE_OFFSET = np.array([0.01234, 0.04321, 0.02718])
KITTI_00 = DATA / "kitti_odometry_00_first6"


def run_reference(case_path: Path, out: Path) -> None:
    """(Python 3.10 venv) Integrate a case with vdbfusion; write grids, meshes, time and peak memory growth."""
    import vdbfusion

    case = dict(np.load(case_path))
    scans = [(np.ascontiguousarray(p), np.ascontiguousarray(o)) for p, o in case_scans(case)]
    out.mkdir(parents=True, exist_ok=True)
    volume = vdbfusion.VDBVolume(float(case["voxel_size"]), float(case["sdf_trunc"]), bool(case["space_carving"]))
    reset_peak_rss()
    rss_before = rss_kib("VmRSS")
    start = time.perf_counter()
    for points, origin in scans:
        volume.integrate(points, origin)
    seconds = time.perf_counter() - start
    peak_growth_mib = (rss_kib("VmHWM") - rss_before) / 1024
    volume.extract_vdb_grids(str(out / "grids.vdb"))
    for i, m in enumerate(case["min_weights"]):
        vertices, faces = volume.extract_triangle_mesh(fill_holes=False, min_weight=float(m))
        faces = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
        np.savez(out / f"mesh_{i}.npz", vertices=np.asarray(vertices), faces=faces)
    (out / "timing.json").write_text(
        json.dumps(
            {"integrate_s": seconds, "points": int(case["scan_ends"][-1]), "peak_rss_growth_mib": peak_growth_mib}
        )
    )


def read_vdb(grids_path: Path, out: Path) -> None:
    """(python3 with pyopenvdb) VDBFusion's D(x) and W(x) grids -> ijk (V,3) int32, tsdf, weight (V,) float32."""
    import pyopenvdb

    grids = {g.name: g for g in pyopenvdb.readAll(str(grids_path))[0]}

    def active(grid):
        cells = [(it["min"], it["value"]) for it in grid.citerOnValues() if it["count"] == 1]
        if len(cells) != grid.activeVoxelCount():
            raise ValueError(f"{grids_path}: {grid.name} holds active tiles, expected single voxels only")
        ijk = np.array([c for c, _ in cells], np.int32).reshape(-1, 3)
        return ijk, np.array([v for _, v in cells], np.float32)

    ijk, tsdf = active(grids["D(x): signed distance grid"])
    ijk_w, weight = active(grids["W(x): weights grid"])
    order, order_w = np.lexsort(ijk.T[::-1]), np.lexsort(ijk_w.T[::-1])
    if not np.array_equal(ijk[order], ijk_w[order_w]):
        raise ValueError(f"{grids_path}: tsdf and weight grids cover different voxels")
    np.savez(out, ijk=ijk[order], tsdf=tsdf[order], weight=weight[order_w])


def simulated_scans(workdir: Path, n_scans: int, stride: int, seed: int) -> list[tuple[np.ndarray, np.ndarray]]:
    """A drive from `mosmap simulate` (hdl64), every `stride`-th point, world metres, shifted by SCENE_OFFSET.

    The simulated street has axis-aligned planes at round coordinates; the shift keeps them off grid planes.
    """
    from mapping.simulation import simulate

    root = workdir / "sim"
    simulate(root, "hdl64", n_scans, seed)
    return sequence_scans(root, n_scans, stride, SCENE_OFFSET)


def cases(workdir: Path) -> dict[str, Path]:
    """Write every fixture case's inputs under workdir; returns case name -> inputs path."""
    kitti = kiss_icp_scans(
        [KITTI_00 / "velodyne" / f"{i:06d}.bin" for i in range(3)],
        keep_range=(3.0, 40.0),
        stride=12,
        offset=SCENE_OFFSET,
    )
    kitti_source = "KITTI odometry 00 scans 0-2, KISS-ICP poses"
    sim = simulated_scans(workdir, n_scans=4, stride=16, seed=7)
    sim_source = "mosmap simulate --sensor hdl64 --scans 4 --seed 7, every 16th point"
    specs = {
        "kitti00_3scans": (kitti, 0.1, 0.3, False, (0.0, 2.0), kitti_source),
        "kitti00_space_carving": ([(p[::8], o) for p, o in kitti[:2]], 0.2, 0.6, True, (0.0,), kitti_source),
        "sim_hdl64_4scans": (sim, 0.1, 0.3, False, (0.0, 2.0), sim_source),
    }
    paths = {}
    for name, (scans, voxel, trunc, carve, min_weights, source) in specs.items():
        paths[name] = workdir / f"{name}_inputs.npz"
        save_case(paths[name], scans, voxel, trunc, carve, min_weights, source)
    return paths


def write_fixtures(out: Path) -> None:
    """Build the cases, run vdbfusion on each, store inputs + its voxels + meshes, print our parity."""
    import trimesh

    from mapping.mesh_metrics import chamfer_distance

    out.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory() as tmp:
        for name, inputs in cases(Path(tmp)).items():
            ref = vdbfusion_reference(inputs, Path(tmp) / name)
            case = dict(np.load(inputs))
            meshes = {f"mesh{i}_{k}": m[k] for i, m in enumerate(ref["meshes"]) for k in ("vertices", "faces")}
            np.savez_compressed(
                out / f"{name}.npz", **case, ijk=ref["ijk"], tsdf=ref["tsdf"], weight=ref["weight"], **meshes
            )
            ours = integrate_case(case)
            stats = compare_voxels(ours.voxels(), (ref["ijk"], ref["tsdf"], ref["weight"]))
            for i, m in enumerate(case["min_weights"]):
                reference = trimesh.Trimesh(ref["meshes"][i]["vertices"], ref["meshes"][i]["faces"], process=False)
                stats[f"chamfer_m_min_weight_{m:g}"] = chamfer_distance(ours.extract_mesh(float(m)), reference)
            print(name, json.dumps(stats))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = parser.add_subparsers(dest="command", required=True)
    fixtures = sub.add_parser("fixtures")
    fixtures.add_argument("--out", type=Path, default=FIXTURES)
    reference = sub.add_parser("reference")
    reference.add_argument("inputs", type=Path)
    reference.add_argument("out", type=Path)
    grids = sub.add_parser("read-vdb")
    grids.add_argument("grids", type=Path)
    grids.add_argument("out", type=Path)
    args = parser.parse_args()
    if args.command == "fixtures":
        write_fixtures(args.out.resolve())
    elif args.command == "reference":
        run_reference(args.inputs, args.out)
    else:
        read_vdb(args.grids, args.out)


if __name__ == "__main__":
    main()
