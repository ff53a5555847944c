"""A simulated drive in every street layout: files, loaders, poses against scans and mesh, labels against agent
boxes, determinism."""

import json
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from mapping.cli import app
from mapping.io.mesh_io import load_mesh
from mapping.io.poses import interpolate_poses, read_kitti_poses
from mapping.io.semantic_kitti import SemanticKittiSequence, is_moving, read_calib, semantic_class
from mapping.simulation.drive import build_world
from mapping.simulation.geometry import poses_from, rotation_matrices
from mapping.simulation.layouts import LAYOUTS
from mapping.simulation.sensors import SENSORS
from mapping.simulation.trajectory import Trajectory
from tests.street_scenes import in_lanes

SCANS = 5
PERIOD = 0.1


@pytest.fixture(scope="module", params=LAYOUTS)
def layout(request) -> str:
    return request.param


@pytest.fixture(scope="module")
def drive(tmp_path_factory, layout) -> Path:
    """`mosmap simulate OUT --sensor hdl64 --scans 5 --seed 0 --layout LAYOUT`, run through the CLI."""
    out = tmp_path_factory.mktemp("drive")
    arguments = ["simulate", str(out), "--sensor", "hdl64", "--scans", str(SCANS), "--seed", "0", "--layout", layout]
    result = CliRunner().invoke(app, arguments)
    assert result.exit_code == 0, result.output
    return out


@pytest.fixture(scope="module")
def world(layout):
    """The world the drive was cast in."""
    return build_world(SENSORS["hdl64"], SCANS, 0, layout)


@pytest.fixture(scope="module")
def sequence(drive) -> SemanticKittiSequence:
    return SemanticKittiSequence(drive, "00")


@pytest.fixture(scope="module")
def world_points(sequence):
    """Per scan: points deskewed into the world frame with the true poses, labels and absolute point times."""
    poses, pose_times = sequence.poses, sequence.timestamps
    out = []
    for k in range(len(sequence)):
        points = sequence.scan(k)[:, :3].astype(np.float64)
        times = pose_times[k] - PERIOD + sequence.point_times(k)
        at = interpolate_poses(pose_times, poses, times)
        world = np.einsum("nij,nj->ni", at[:, :3, :3], points) + at[:, :3, 3]
        out.append((points, world, sequence.labels(k), times))
    return out


@pytest.fixture(scope="module")
def mesh_scene(sequence):
    import open3d as o3d

    static_mesh = load_mesh(sequence.folder / "static_mesh.ply")
    vertices, triangles = static_mesh.vertices, static_mesh.faces
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(vertices.astype(np.float32), triangles.astype(np.uint32))
    return scene


def test_output_layout(drive, sequence):
    folder = drive / "sequences" / "00"
    for name in ("poses.txt", "calib.txt", "times.txt", "static_mesh.ply", "agents.json"):
        assert (folder / name).is_file(), name
    for sub, suffix in (("velodyne", ".bin"), ("labels", ".label"), ("timestamps", ".npy")):
        assert sorted(p.name for p in (folder / sub).iterdir()) == [f"{k:06d}{suffix}" for k in range(SCANS)]
    assert len(sequence) == SCANS
    np.testing.assert_allclose(sequence.timestamps, (np.arange(SCANS) + 1) * PERIOD)
    for k in range(SCANS):
        times = sequence.point_times(k)
        assert len(times) == len(sequence.scan(k)) == len(sequence.labels(k))
        assert times.min() >= 0 and times.max() < PERIOD


def test_kiss_icp_kitti_loader_reads_the_drive(drive, sequence):
    from kiss_icp.datasets.kitti import KITTIOdometryDataset

    dataset = KITTIOdometryDataset(str(drive), "00")
    assert len(dataset) == SCANS
    for k in (0, SCANS - 1):
        frame, _ = dataset[k]
        assert frame.shape == (len(sequence.labels(k)), 3)
    np.testing.assert_allclose(dataset.gt_poses, sequence.poses, atol=1e-5)


def test_poses_txt_is_in_the_camera_frame_and_tr_turns_it_into_the_true_lidar_poses(drive, sequence, world):
    folder = drive / "sequences" / "00"
    tr = read_calib(folder / "calib.txt")["Tr"]
    assert not np.allclose(tr, np.eye(4), atol=0.1), "KITTI-like, non-identity Tr"
    camera = read_kitti_poses(folder / "poses.txt")
    state = world.ego.sample((np.arange(SCANS) + 1) * PERIOD)
    truth = poses_from(state["position"], state["yaw"], state["pitch"], state["roll"])
    np.testing.assert_allclose(np.linalg.inv(tr) @ camera @ tr, truth, atol=1e-6)
    np.testing.assert_allclose(sequence.poses[0], np.eye(4), atol=1e-6)
    assert np.linalg.norm(truth[-1, :3, 3] - truth[0, :3, 3]) > 1.5, "the ego drives"
    assert not np.allclose(camera[1:, :3, 3], truth[1:, :3, 3], atol=0.1)


def test_deskewed_static_points_lie_on_the_static_mesh(world_points, mesh_scene, sequence):
    poses = sequence.poses
    for k, (points, world, labels, _) in enumerate(world_points):
        static = semantic_class(labels) == 9
        distance = mesh_scene.compute_distance(world[static].astype(np.float32)).numpy()
        assert np.median(distance) < 0.02 and np.percentile(distance, 90) < 0.05, f"scan {k}"
        skewed = points[static] @ poses[k][:3, :3].T + poses[k][:3, 3]
        skewed_distance = mesh_scene.compute_distance(skewed.astype(np.float32)).numpy()
        assert np.percentile(skewed_distance, 90) > 1.5 * np.percentile(distance, 90), (
            "scans carry the motion within the sweep"
        )


def test_no_static_point_stands_over_a_driving_lane(world_points, world):
    for points, world_xyz, labels, _ in world_points:
        static = (semantic_class(labels) == 9) & (np.linalg.norm(points, axis=1) > 3.0)  # the carrier car aside
        # a few mixed pixels (a corner pole's edge against a facade across a junction, the carrier car's edge against
        # the road) float over a lane (none without them); a wall, pole or parked car standing in one gives hundreds
        assert in_lanes(world, world_xyz[static]).sum() <= 3e-4 * static.sum(), "agents and clutter only"


def test_consecutive_scans_align_with_the_true_poses(world_points):
    from scipy.spatial import cKDTree

    for (p0, w0, l0, _), (p1, w1, l1, _) in zip(world_points[:-1], world_points[1:], strict=True):
        near0 = (semantic_class(l0) == 9) & (np.linalg.norm(p0, axis=1) < 20)
        near1 = (semantic_class(l1) == 9) & (np.linalg.norm(p1, axis=1) < 20)
        distance, _ = cKDTree(w0[near0]).query(w1[near1])
        assert np.median(distance) < 0.05


def agent_frame(agent: dict, world: np.ndarray, times: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """World points (N,3) in the agent's body frame at their own times, and the agent's speed then."""
    state = Trajectory.from_json(agent["trajectory"]).sample(times)
    rotation = rotation_matrices(state["yaw"], state["pitch"], state["roll"])
    return np.einsum("nji,nj->ni", rotation, world - state["position"]), state["speed"]


def in_box(local: np.ndarray, box: dict, margin: float) -> np.ndarray:
    return (
        (np.abs(local[:, 0]) <= box["length"] / 2 + margin)
        & (np.abs(local[:, 1]) <= box["width"] / 2 + margin)
        & (local[:, 2] >= -margin)
        & (local[:, 2] <= box["height"] + margin)
    )


def test_moving_labels_lie_on_agents_moving_at_that_instant(world_points, sequence):
    agents = json.loads((sequence.folder / "agents.json").read_text())["agents"]
    moving_total = 0
    for points, world, labels, times in world_points:
        moving = is_moving(labels)
        instance = (labels >> 16).astype(np.int64) - 1
        assert (instance[moving] >= 0).all(), "every moving point names its agent"
        moving_total += moving.sum()
        for agent in agents:
            mine = instance == agent["id"]
            if not mine.any():
                continue
            local, speed = agent_frame(agent, world[mine], times[mine])
            # range noise grows with range: at grazing incidence the beam footprint term alone reaches 3.2 mm a
            # metre on the hdl64 (divergence / 2 x tan of the steepest incidence modelled), so 0.15 m plus 5 mm a
            # metre (about 1.5 of those worst-case sigmas); a point on the wrong agent or a mislabelled wall is
            # metres off
            slack = 0.15 + 0.005 * np.linalg.norm(points[mine], axis=1)
            assert in_box(local, agent["box"], slack).all(), f"agent {agent['id']} points outside its box"
            classes = semantic_class(labels[mine])
            np.testing.assert_array_equal(classes, np.where(speed > 0.1, agent["moving_class"], agent["static_class"]))
    assert moving_total > 200


def test_static_points_are_not_on_moving_agents(world_points, sequence):
    agents = json.loads((sequence.folder / "agents.json").read_text())["agents"]
    for _, world, labels, times in world_points:
        static = semantic_class(labels) == 9
        for agent in agents:
            local, speed = agent_frame(agent, world[static], times[static])
            assert not (in_box(local, agent["box"], -0.15) & (speed > 0.1)).any()


def test_agents_file_reads_back_the_simulated_agents(sequence, world):
    from mapping.simulation.agents import read_agents

    agents = read_agents(sequence.folder / "agents.json")
    assert [(a.id, a.kind, a.behaviour, a.length) for a in agents] == [
        (a.id, a.kind, a.behaviour, a.length) for a in world.agents
    ]
    for mine, truth in zip(agents, world.agents, strict=True):
        np.testing.assert_array_equal(mine.trajectory.position, truth.trajectory.position)
        np.testing.assert_array_equal(mine.trajectory.yaw, truth.trajectory.yaw)


def test_static_mesh_holds_parked_cars(sequence, world):
    static_mesh = load_mesh(sequence.folder / "static_mesh.ply")
    vertices, triangles = static_mesh.vertices, static_mesh.faces
    np.testing.assert_array_equal(triangles, world.static_mesh.triangles)
    np.testing.assert_allclose(vertices, world.static_mesh.vertices, atol=1e-6)
    from mapping.simulation.meshes import MATERIAL_ID

    assert (world.static_mesh.materials == MATERIAL_ID["tyre"]).sum() >= 4 * 24, "several parked cars"


def test_same_seed_same_bytes_other_seed_other_drive(tmp_path):
    from mapping.simulation import simulate

    runs = [simulate(tmp_path / name, "vlp32", 3, seed) for name, seed in (("a", 3), ("b", 3), ("c", 4))]
    files = sorted(p.relative_to(runs[0]) for p in runs[0].rglob("*") if p.is_file())
    assert len(files) == 3 * 3 + 5
    for name in files:
        assert (runs[0] / name).read_bytes() == (runs[1] / name).read_bytes(), name
    assert (runs[0] / "velodyne/000000.bin").read_bytes() != (runs[2] / "velodyne/000000.bin").read_bytes()


def test_cli_rejects_unknown_sensor_and_empty_drive(tmp_path):
    runner = CliRunner()
    unknown = runner.invoke(app, ["simulate", str(tmp_path), "--sensor", "hdl32"])
    assert unknown.exit_code != 0 and "unknown sensor 'hdl32'" in unknown.output
    empty = runner.invoke(app, ["simulate", str(tmp_path), "--scans", "0"])
    assert empty.exit_code != 0 and "at least 1" in empty.output
    assert not (tmp_path / "sequences").exists()


def test_simulate_replaces_its_own_drive_but_not_other_data(tmp_path):
    from mapping.io.semantic_kitti import write_scan

    runner = CliRunner()
    first = runner.invoke(app, ["simulate", str(tmp_path / "sim"), "--sensor", "livox-mid40", "--scans", "3"])
    assert first.exit_code == 0, first.output
    again = runner.invoke(app, ["simulate", str(tmp_path / "sim"), "--sensor", "livox-mid40", "--scans", "1"])
    assert again.exit_code == 0, again.output
    assert (
        len(SemanticKittiSequence(tmp_path / "sim")) == 1
        and len(list((tmp_path / "sim/sequences/00/labels").iterdir())) == 1
    )
    write_scan(tmp_path / "real/sequences/00/velodyne/000000.bin", np.ones((10, 4)))
    refused = runner.invoke(app, ["simulate", str(tmp_path / "real"), "--scans", "1"])
    assert refused.exit_code != 0 and "simulate did not write" in refused.output
    assert (tmp_path / "real/sequences/00/velodyne/000000.bin").stat().st_size == 160
    forced = runner.invoke(
        app, ["simulate", str(tmp_path / "real"), "--sensor", "livox-mid40", "--scans", "1", "--overwrite"]
    )
    assert forced.exit_code == 0, forced.output


def test_interrupted_simulation_keeps_the_earlier_drive(tmp_path):
    from mapping.simulation import simulate

    folder = simulate(tmp_path, "livox-mid40", 2, seed=0)
    before = {p.relative_to(folder): p.read_bytes() for p in folder.rglob("*") if p.is_file()}

    def crash(done: int, _total: int) -> None:
        if done == 2:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        simulate(tmp_path, "livox-mid40", 4, seed=1, progress=crash)
    after = {p.relative_to(folder): p.read_bytes() for p in folder.rglob("*") if p.is_file()}
    assert after == before
    assert [p.name for p in (tmp_path / "sequences").iterdir()] == ["00"], "no half-written drive left behind"


def test_interrupted_simulation_into_a_new_folder_leaves_nothing(tmp_path):
    from mapping.simulation import simulate

    def crash(done: int, _total: int) -> None:
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        simulate(tmp_path / "new" / "drive", "livox-mid40", 2, seed=0, progress=crash)
    assert list(tmp_path.iterdir()) == [], "the folders it made are gone"


def error_line(result) -> str:
    """The one line a failed command printed."""
    lines = result.output.strip().splitlines()
    assert len(lines) == 1, result.output
    return lines[0]


def test_cli_bad_arguments_give_one_line_and_leave_nothing(tmp_path):
    runner = CliRunner()
    negative = runner.invoke(app, ["simulate", str(tmp_path / "out"), "--seed", "-1", "--scans", "1"])
    assert negative.exit_code == 2 and error_line(negative) == "error: seed must be 0 or more, got -1"
    a_file = tmp_path / "notes.txt"
    a_file.write_text("keep me")
    for target in (a_file, a_file / "sub"):
        result = runner.invoke(app, ["simulate", str(target), "--scans", "1"])
        assert result.exit_code == 2 and error_line(result).startswith(f"error: {target}: ")
        assert "not a folder" in result.output
    assert sorted(p.name for p in tmp_path.iterdir()) == ["notes.txt"] and a_file.read_text() == "keep me"


def test_cli_refuses_a_sequence_folder_and_misplaced_files_before_simulating(tmp_path):
    runner = CliRunner()
    sequence = tmp_path / "real"
    (sequence / "velodyne").mkdir(parents=True)
    result = runner.invoke(app, ["simulate", str(sequence), "--scans", "1"])
    assert result.exit_code == 2 and "a sequence folder (it has velodyne/)" in error_line(result)
    for blocker in ("sequences/00", "poses"):
        out = tmp_path / blocker.replace("/", "-")
        (out / blocker).parent.mkdir(parents=True, exist_ok=True)
        (out / blocker).write_text("keep me")
        result = runner.invoke(app, ["simulate", str(out), "--scans", "1"])
        assert result.exit_code == 2 and error_line(result) == f"error: {out / blocker}: a file, not a folder"
        assert (out / blocker).read_text() == "keep me"
    assert not list(tmp_path.rglob("velodyne/*"))


def test_cli_help_shows_flags_without_a_value_and_the_usage_names_out():
    help_text = CliRunner().invoke(app, ["simulate", "--help"]).output
    assert "[OPTIONS] OUT" in help_text.splitlines()[0] and "{" not in help_text.splitlines()[0]
    assert "<bool>" not in help_text
    overwrite = next(line for line in help_text.splitlines() if "--overwrite" in line)
    assert overwrite.split()[:2] == ["--overwrite", "Replace"]


def test_cli_counts_one_scan_in_the_singular(tmp_path):
    result = CliRunner().invoke(app, ["simulate", str(tmp_path), "--sensor", "livox-mid40", "--scans", "1"])
    assert result.exit_code == 0 and result.output.strip().endswith(f"wrote 1 scan to {tmp_path}/sequences/00")


def test_the_clis_sensor_and_layout_names_are_the_simulators():
    """The CLI spells them out to stay import-light; they must not drift from the simulator's own lists."""
    from mapping import cli
    from mapping.simulation import SENSORS
    from mapping.simulation.layouts import LAYOUTS

    assert cli.SENSOR_NAMES == tuple(SENSORS) and cli.LAYOUT_NAMES == tuple(LAYOUTS)
