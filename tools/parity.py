"""What the parity tools, the benchmarks and the TSDF tests share: where the real data and the reference
libraries' interpreters are, memory probes, TSDF parity cases and vdbfusion runs.

Locations come from environment variables with defaults beside the checkout:
    MOSMAP_DATA              real scans (default ../shared/data)
    MOSMAP_VDB_VENV          Python 3.10 venv with vdbfusion 0.1.6 (default ../vdb-venv; tools/setup_vdbfusion_venv.sh)
    MOSMAP_PYOPENVDB_PYTHON  an interpreter with pyopenvdb (default /usr/bin/python3, Debian's python3-openvdb)
    MOSMAP_ME_VENV           venv with MinkowskiEngine 0.5.4 CPU (default ../me-venv; tools/build_minkowski.sh)

A TSDF parity case is a list of scans with sensor origins in world metres, stored as an npz: points
(N,3) float64 of all scans in order, scan_ends (S,), origins (S,3), voxel_size, sdf_trunc, space_carving,
min_weights (one mesh each) and source. Top-level imports are numpy and the standard library only: this
module also loads in the vdbfusion venv and in the system python3, which have neither mosmap nor numba.
"""

import os
import subprocess
from collections.abc import Mapping
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
DATA = Path(os.environ.get("MOSMAP_DATA", ROOT.parent / "shared" / "data"))
VDB_PYTHON = Path(os.environ.get("MOSMAP_VDB_VENV", ROOT.parent / "vdb-venv")) / "bin" / "python"
PYOPENVDB_PYTHON = Path(os.environ.get("MOSMAP_PYOPENVDB_PYTHON", "/usr/bin/python3"))
ME_PYTHON = Path(os.environ.get("MOSMAP_ME_VENV", ROOT.parent / "me-venv")) / "bin" / "python"
_NO_OFFSET = np.zeros(3)  # read-only default: scans stay where they are

Voxels = tuple[np.ndarray, np.ndarray, np.ndarray]
Scans = list[tuple[np.ndarray, np.ndarray]]


def save_case(
    path: Path,
    scans: Scans,
    voxel_size: float,
    sdf_trunc: float,
    space_carving: bool,
    min_weights: tuple[float, ...],
    source: str,
) -> None:
    """Write one case (see the module docstring) from (points (n,3), origin (3,)) per scan."""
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


def case_scans(case: Mapping) -> Scans:
    """(points (n,3), origin (3,)) per scan of a loaded case (each array read once)."""
    points, ends, origins = case["points"], case["scan_ends"], case["origins"]
    starts = np.concatenate([[0], ends[:-1]])
    return [(points[a:b], origins[i]) for i, (a, b) in enumerate(zip(starts, ends, strict=True))]


def integrate_case(case: Mapping, **options):
    """A mapping.tsdf.TSDFVolume with every scan of a case integrated in order; `options` go to TSDFVolume
    (threads=...)."""
    from mapping.tsdf import TSDFVolume

    volume = TSDFVolume(float(case["voxel_size"]), float(case["sdf_trunc"]), bool(case["space_carving"]), **options)
    for points, origin in case_scans(case):
        volume.integrate(points, origin)
    return volume


def compare_voxels(ours: Voxels, reference: Voxels) -> dict[str, float]:
    """Agreement of two voxel sets (ijk (V,3), tsdf (V,) metres, weight (V,)).

    shared = |common voxels| / |voxels in either|; tsdf and weight differences over the common voxels.
    """
    from belief.voxel_hash import pack_coords

    keys_a, keys_b = pack_coords(ours[0]), pack_coords(reference[0])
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


def checkout_python(checkout: Path) -> Path:
    """Another checkout's own venv interpreter, for a baseline measured beside this one (this venv's editable
    install maps `mos`, `mapping` and `belief` to this checkout, so it cannot run another's); exits naming it."""
    python = Path(checkout) / ".venv" / "bin" / "python"
    if not python.is_file():
        raise SystemExit(f"error: {checkout}: no .venv/bin/python (install that checkout into its own venv)")
    return python


def rss_kib(field: str) -> int:
    """This process's resident memory from /proc/self/status: VmRSS (now) or VmHWM (peak), KiB."""
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith(field + ":"):
            return int(line.split()[1])
    raise RuntimeError(f"{field} missing from /proc/self/status")


def reset_peak_rss() -> None:
    """Make VmHWM start again from the current RSS (Linux clear_refs), to measure one step's peak."""
    Path("/proc/self/clear_refs").write_text("5")


def run_tool(python: Path, module: str, *args: str) -> None:
    """Run `python -m tools.<module> ARGS` from the repository root (so `tools` and `mapping` import)."""
    if not python.exists():
        raise FileNotFoundError(f"{python} not found: see tools/parity.py for the variable that names it")
    subprocess.run([str(python), "-m", f"tools.{module}", *args], check=True, cwd=ROOT)


def run_vdbfusion(case_path: Path, workdir: Path) -> dict:
    """Integrate a case with vdbfusion in its venv; returns its timing.json (integrate_s, points, memory)."""
    import json

    run_tool(VDB_PYTHON, "vdbfusion_parity", "reference", str(case_path.resolve()), str(workdir.resolve()))
    return json.loads((workdir / "timing.json").read_text())


def vdbfusion_reference(case_path: Path, workdir: Path) -> dict:
    """vdbfusion's result for a case: ijk, tsdf, weight arrays, meshes (one per min weight) and its timing."""
    result = run_vdbfusion(case_path, workdir)
    grids, voxels = (workdir / "grids.vdb").resolve(), (workdir / "voxels.npz").resolve()
    run_tool(PYOPENVDB_PYTHON, "vdbfusion_parity", "read-vdb", str(grids), str(voxels))
    result.update(np.load(voxels))
    result["meshes"] = [dict(np.load(workdir / f"mesh_{i}.npz")) for i in range(len(np.load(case_path)["min_weights"]))]
    return result


def _to_world(points: np.ndarray, pose: np.ndarray, offset: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Sensor-frame points (N,3) and a (4,4) world <- sensor pose -> (world points + offset, origin + offset)."""
    return points @ pose[:3, :3].T + pose[:3, 3] + offset, pose[:3, 3] + offset


def kiss_icp_scans(
    paths: list[Path], keep_range: tuple[float, float] = (0.0, np.inf), stride: int = 1, offset: np.ndarray = _NO_OFFSET
) -> Scans:
    """Real KITTI .bin scans registered with mosmap's odometry (MapMOS's settings), in world metres.

    Registration sees every point; every `stride`-th point within `keep_range` metres is returned.
    """
    from mapping.io.semantic_kitti import read_scan
    from mapping.odometry import Odometry
    from mosmap_common import within_range

    odometry = Odometry()
    scans = []
    for path in paths:
        points = read_scan(path)[:, :3].astype(np.float64)
        pose = odometry.register(points).pose
        scans.append(_to_world(points[within_range(points, *keep_range)][::stride], pose, offset))
    return scans


def sequence_scans(root: Path, n_scans: int, stride: int = 1, offset: np.ndarray = _NO_OFFSET) -> Scans:
    """The first n_scans of a SemanticKITTI sequence (e.g. `mosmap simulate` output), every `stride`-th
    point, in world metres (its poses.txt)."""
    from mapping.io.semantic_kitti import SemanticKittiSequence

    sequence = SemanticKittiSequence(root)
    poses = sequence.poses
    return [
        _to_world(sequence.scan(i)[::stride, :3].astype(np.float64), poses[i], offset)
        for i in range(min(n_scans, len(sequence)))
    ]
