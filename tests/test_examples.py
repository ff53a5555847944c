"""The scripts in examples/ run as a newcomer copies them, with the shipped model, on a small simulated drive."""

import subprocess
import sys
from pathlib import Path

import pytest

from mapping.io.mesh_io import load_mesh
from mapping.io.semantic_kitti import read_labels
from mapping.simulation import simulate
from tests.bag_writers import write_livox_bag, write_pointcloud_bag

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def drives(tmp_path_factory):
    root = tmp_path_factory.mktemp("examples")
    return {
        "vlp32": simulate(root / "vlp32", "vlp32", 4, seed=31),
        "livox": simulate(root / "livox", "livox-mid40", 5, seed=32),
    }


def _example(name: str, *args, status: int = 0) -> subprocess.CompletedProcess:
    done = subprocess.run(
        [sys.executable, str(ROOT / "examples" / name), *map(str, args)], capture_output=True, text=True, cwd=ROOT
    )
    assert done.returncode == status, done.stderr[-2000:]
    return done


def test_clean_bin_folder_writes_a_mesh_and_labels(drives, tmp_path):
    _example("clean_bin_folder.py", drives["vlp32"], tmp_path, "-n", 3)
    assert len(load_mesh(tmp_path / "meshes" / "belief.ply").faces) > 100
    assert len(list((tmp_path / "labels" / "belief").glob("*.label"))) == 3


def test_clean_a_flat_folder_of_bin_files_through_kiss_icps_generic_loader(drives, tmp_path):
    _example("clean_bin_folder.py", drives["vlp32"] / "velodyne", tmp_path, "-n", 3)
    assert len(list((tmp_path / "labels" / "scan").glob("*.label"))) == 3


def test_mesh_for_planner_writes_an_obj_at_the_chosen_voxel(drives, tmp_path):
    _example("mesh_for_planner.py", drives["vlp32"], tmp_path, "--voxel", "0.25", "-n", 3)
    assert len(load_mesh(tmp_path / "meshes" / "belief.obj").faces) > 50
    assert "voxel_size: 0.25" in (tmp_path / "config.yaml").read_text()
    mesh = (tmp_path / "meshes" / "belief.obj").read_bytes()
    again = _example("mesh_for_planner.py", drives["vlp32"], tmp_path, "--voxel", "0.3", status=2)
    assert again.stderr.startswith(f"error: {tmp_path}: holds an earlier run") and "--overwrite" in again.stderr
    assert (tmp_path / "meshes" / "belief.obj").read_bytes() == mesh


def test_livox_drive_uses_the_livox_odometry(drives, tmp_path):
    out = _example("livox_drive.py", drives["livox"], tmp_path, "-n", 5).stdout
    assert "5 Livox scans" in out
    assert "voxel_size: 0.25" in (tmp_path / "config.yaml").read_text()
    label = sorted((tmp_path / "labels" / "belief").glob("*.label"))[0]
    assert len(read_labels(label)) == len(read_labels(drives["livox"] / "labels" / label.name))


def test_ros2_bag_cleans_a_pointcloud2_bag(drives, tmp_path):
    bag = write_pointcloud_bag(
        tmp_path / "bag", drives["vlp32"], "mcap", topics=("/velodyne_points",), time_field="time"
    )
    out = _example("ros2_bag.py", bag, tmp_path / "out", "-n", 3, "--deskew").stdout
    assert "3 scans of /velodyne_points" in out
    assert "deskew: true" in (tmp_path / "out" / "config.yaml").read_text()
    labels = sorted((tmp_path / "out" / "labels" / "belief").glob("*.label"))
    assert [len(read_labels(p)) for p in labels] == [
        len(read_labels(drives["vlp32"] / "labels" / p.name)) for p in labels
    ]


def test_livox_bag_merges_custommsg_packets_into_scans(drives, tmp_path):
    bag = write_livox_bag(tmp_path / "bag", drives["livox"], "sqlite3", packets=4, package="livox_ros_driver2")
    out = _example("livox_bag.py", bag, tmp_path / "out", "-n", 5).stdout
    assert "5 Livox scans of /livox/lidar" in out
    labels = sorted((tmp_path / "out" / "labels" / "belief").glob("*.label"))
    assert [len(read_labels(p)) for p in labels] == [
        len(read_labels(drives["livox"] / "labels" / p.name)) for p in labels
    ]
