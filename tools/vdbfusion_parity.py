"""Golden fixtures from the real vdbfusion, so CI checks our TSDF kernel against it without installing it.

vdbfusion 0.1.6 installs only on Python <= 3.10 with numpy < 2 and its wheels cannot hand their grids to
Python, so this script runs under three interpreters (tools/setup_vdbfusion_venv.sh makes the other two):

  python tools/vdbfusion_parity.py fixtures [--out DIR]      project venv: build inputs, drive the others,
                                                           write DIR/<case>.npz and print parity figures
  VDB_PY tools/vdbfusion_parity.py reference IN.npz OUT/     Python 3.10 venv: integrate with vdbfusion,
                                                           write OUT/grids.vdb, OUT/mesh_<m>.npz, OUT/timing.json
  SYS_PY tools/vdbfusion_parity.py read-vdb GRIDS.vdb OUT.npz  Debian python3 + python3-openvdb: grids -> arrays

Inputs (a case = a list of scans with sensor origins, world metres): three real KITTI odometry 00 scans
with KISS-ICP poses, with and without space carving, and a simulated drive when `mosmap simulate` exists.
Every scene is shifted by an offset that is no multiple of the voxel size, keeping points off grid planes.
Top-level imports are numpy and the standard library only: each interpreter imports what its part needs.
"""

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
VDB_PYTHON = os.environ.get("VDBFUSION_PYTHON", "/work/vdb-venv/bin/python")
PYOPENVDB_PYTHON = os.environ.get("PYOPENVDB_PYTHON", "/usr/bin/python3")
FIXTURES = ROOT / "tests" / "fixtures" / "vdbfusion"
SCENE_OFFSET = np.array([0.01234, 0.04321, 0.02718])
_NO_OFFSET = np.zeros(3)  # read-only default: scans stay where they are
KITTI_00 = ROOT.parent / "shared" / "data" / "kitti_odometry_00_first6"


def save_case(
    path: Path,
    scans: list[tuple[np.ndarray, np.ndarray]],
    voxel_size: float,
    sdf_trunc: float,
    space_carving: bool,
    min_weights: tuple[float, ...],
    source: str,
) -> None:
    """One case as npz: points (N,3) float64 of all scans in order, scan_ends (S,), origins (S,3), settings."""
    np.savez_compressed(
        path,
        points=np.concatenate([p for p, _ in scans]),
        scan_ends=np.cumsum([len(p) for p, _ in scans]),
        origins=np.stack([o for _, o in scans]),
        voxel_size=voxel_size,
        sdf_trunc=sdf_trunc,
        space_carving=space_carving,
        min_weights=np.asarray(min_weights, np.float64),
        source=source,
    )


def case_scans(case) -> list[tuple[np.ndarray, np.ndarray]]:
    """(points (n,3), origin (3,)) per scan of a loaded case npz (each array read once)."""
    points, ends, origins = case["points"], case["scan_ends"], case["origins"]
    starts = np.concatenate([[0], ends[:-1]])
    return [(points[a:b], origins[i]) for i, (a, b) in enumerate(zip(starts, ends, strict=True))]


def rss_kib(field: str) -> int:
    """This process's resident memory from /proc/self/status: VmRSS (now) or VmHWM (peak), KiB."""
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith(field + ":"):
            return int(line.split()[1])
    raise RuntimeError(f"{field} missing from /proc/self/status")


def reset_peak_rss() -> None:
    """Make VmHWM start again from the current RSS (Linux clear_refs), to measure one step's peak."""
    Path("/proc/self/clear_refs").write_text("5")


def run_reference(case_path: Path, out: Path) -> None:
    """(Python 3.10 venv) Integrate a case with vdbfusion; write grids, meshes, time and peak memory growth."""
    sys.path.insert(0, str(ROOT))
    from mapping.tsdf import TSDFVolume

    case = dict(np.load(case_path))
    scans = [(np.ascontiguousarray(p), np.ascontiguousarray(o)) for p, o in case_scans(case)]
    out.mkdir(parents=True, exist_ok=True)
    volume = TSDFVolume(
        float(case["voxel_size"]), float(case["sdf_trunc"]), bool(case["space_carving"]), backend="vdbfusion"
    )
    reset_peak_rss()
    rss_before = rss_kib("VmRSS")
    start = time.perf_counter()
    for points, origin in scans:
        volume.integrate(points, origin)
    seconds = time.perf_counter() - start
    peak_growth_mib = (rss_kib("VmHWM") - rss_before) / 1024
    volume.write_vdb_grids(out / "grids.vdb")
    for i, m in enumerate(case["min_weights"]):
        mesh = volume.extract_mesh(float(m))
        np.savez(out / f"mesh_{i}.npz", vertices=mesh.vertices, faces=mesh.faces)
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


def _run(python: str, *args: str) -> None:
    if not Path(python).exists():
        raise FileNotFoundError(f"{python} not found: run tools/setup_vdbfusion_venv.sh first")
    subprocess.run(
        [python, str(Path(__file__).resolve()), *args], check=True, env=dict(os.environ, PYTHONPATH=str(ROOT)), cwd=ROOT
    )


def run_vdbfusion(case_path: Path, workdir: Path) -> dict:
    """Integrate a case with vdbfusion in the 3.10 venv; returns its timing.json (integrate_s, points, memory)."""
    _run(VDB_PYTHON, "reference", str(case_path), str(workdir))
    return json.loads((workdir / "timing.json").read_text())


def vdbfusion_reference(case_path: Path, workdir: Path) -> dict:
    """vdbfusion's result for a case: ijk, tsdf, weight arrays, meshes (one per min weight) and its timing."""
    result = run_vdbfusion(case_path, workdir)
    _run(PYOPENVDB_PYTHON, "read-vdb", str(workdir / "grids.vdb"), str(workdir / "voxels.npz"))
    result.update(np.load(workdir / "voxels.npz"))
    result["meshes"] = [dict(np.load(workdir / f"mesh_{i}.npz")) for i in range(len(np.load(case_path)["min_weights"]))]
    return result


def _to_world(points: np.ndarray, pose: np.ndarray, offset: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Sensor-frame points (N,3) and a (4,4) world <- sensor pose -> (world points + offset, origin + offset)."""
    return points @ pose[:3, :3].T + pose[:3, 3] + offset, pose[:3, 3] + offset


def kiss_icp_scans(
    paths: list[Path],
    keep_range: tuple[float, float] = (0.0, np.inf),
    stride: int = 1,
    offset: np.ndarray = _NO_OFFSET,
) -> list[tuple[np.ndarray, np.ndarray]]:
    """Real KITTI .bin scans registered with KISS-ICP (MapMOS's odometry settings), in world metres.

    Registration sees every point; every `stride`-th point within `keep_range` metres is returned.
    """
    from kiss_icp.config import load_config
    from kiss_icp.kiss_icp import KissICP

    config = load_config(None)
    config.data.deskew, config.data.min_range, config.data.max_range = False, 3.0, 100.0
    config.mapping.voxel_size = 0.5
    odometry = KissICP(config)
    scans = []
    for path in paths:
        points = np.fromfile(path, np.float32).reshape(-1, 4)[:, :3].astype(np.float64)
        odometry.register_frame(points, np.zeros(0))
        distance = np.linalg.norm(points, axis=1)
        kept = points[(distance > keep_range[0]) & (distance < keep_range[1])][::stride]
        scans.append(_to_world(kept, odometry.last_pose, offset))
    return scans


def sequence_scans(
    root: Path, n_scans: int, stride: int = 1, offset: np.ndarray = _NO_OFFSET
) -> list[tuple[np.ndarray, np.ndarray]]:
    """The first n_scans of a SemanticKITTI sequence (e.g. `mosmap simulate` output), every `stride`-th
    point, in world metres."""
    from mapping.io.semantic_kitti import SemanticKittiSequence

    sequence = SemanticKittiSequence(root)
    poses = sequence.poses
    return [
        _to_world(sequence.scan(i)[::stride, :3].astype(np.float64), poses[i], offset)
        for i in range(min(n_scans, len(sequence)))
    ]


def simulated_scans(workdir: Path, n_scans: int, stride: int, seed: int) -> list[tuple[np.ndarray, np.ndarray]]:
    """A drive from `mosmap simulate` (hdl64), every `stride`-th point, world metres, shifted by SCENE_OFFSET.

    The simulated street has axis-aligned planes at round coordinates; the shift keeps them off grid planes.
    """
    root = workdir / "sim"
    subprocess.run(
        [
            sys.executable,
            "-m",
            "mapping.cli",
            "simulate",
            str(root),
            "--sensor",
            "hdl64",
            "--scans",
            str(n_scans),
            "--seed",
            str(seed),
        ],
        check=True,
        cwd=ROOT,
        env=dict(os.environ, PYTHONPATH=str(ROOT)),
    )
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
    sys.path.insert(0, str(ROOT))
    import trimesh

    from mapping.mesh_metrics import chamfer_distance
    from mapping.tsdf_parity import compare_voxels, integrate_case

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
        write_fixtures(args.out)
    elif args.command == "reference":
        run_reference(args.inputs, args.out)
    else:
        read_vdb(args.grids, args.out)


if __name__ == "__main__":
    main()
