"""`mosmap run` end to end on short simulated drives, with the oracle predictor (tests/oracle.py)."""

import json
import shutil
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

import mos.predictor
from mapping.cli import app
from mapping.datasets import open_drive
from mapping.io.mesh_io import load_mesh
from mapping.io.ply import read_ply_points
from mapping.io.poses import read_kitti_poses, read_tum_poses
from mapping.io.semantic_kitti import SemanticKittiSequence, moving_targets, read_labels, write_sequence_scan
from mapping.odometry import OdometryConfig
from mapping.pipeline import MOVING_LABEL, PipelineConfig, StaticMapPipeline, load_predictor, prepare_output
from mapping.simulation import simulate
from mosmap_common import DataError, within_range
from tests.oracle import OraclePredictor

SCANS = 14
LABEL_FOLDERS = ("belief", "scan", "map", "4dmos")


@pytest.fixture(scope="module")
def drive(tmp_path_factory):
    return simulate(tmp_path_factory.mktemp("sim") / "drive", "hdl64", SCANS, seed=21)


def _run(drive, out, **sections):
    config = PipelineConfig.model_validate(sections)
    prepare_output(out, config)
    return StaticMapPipeline(open_drive(drive), out, config, OraclePredictor(drive)).run()


@pytest.fixture(scope="module")
def oracle_run(drive, tmp_path_factory):
    out = tmp_path_factory.mktemp("run")
    return out, _run(drive, out, outputs={"baselines": True})


def test_every_output_is_written_with_one_label_per_input_point(drive, oracle_run):
    out, metrics = oracle_run
    sequence = SemanticKittiSequence(drive)
    for name in ("belief", "raw", "4dmos"):
        assert len(load_mesh(out / "meshes" / f"{name}.ply").faces) > 1000
    for folder in LABEL_FOLDERS:
        files = sorted((out / "labels" / folder).glob("*.label"))
        assert [f.stem for f in files] == [f.stem for f in sequence.scan_files]  # the delay buffer was flushed
        for index, path in enumerate(files):
            labels = read_labels(path)
            assert len(labels) == len(sequence.scan(index))
            assert set(np.unique(labels)) <= {9, MOVING_LABEL}
    poses = read_kitti_poses(out / "poses_kitti.txt")
    assert len(poses) == SCANS and np.allclose(poses[0], np.eye(4))
    assert len([line for line in (out / "poses_tum.txt").read_text().splitlines() if line[0] != "#"]) == SCANS
    assert len(read_ply_points(out / "static_map.ply")) > 10000
    assert PipelineConfig.from_yaml(out / "config.yaml").outputs.baselines
    assert json.loads((out / "metrics.json").read_text())["scans"] == SCANS
    assert "## Moving object segmentation" in (out / "report.md").read_text()
    assert (out / "figures" / "meshes_top.png").stat().st_size > 10000
    assert not [p for p in out.rglob("*") if ".tmp-" in p.name]


def test_meshes_are_written_as_tiles_with_an_index(drive, tmp_path):
    """Tiles of 8 m (10 blocks): several a mesh, each file listed with its bounds; together the merged mesh."""
    out = tmp_path / "run"
    _run(drive, out, outputs={"tile_size": 8.0, "report": False})
    index = json.loads((out / "meshes" / "tiles" / "index.json").read_text())
    assert index["tile_size_m"] == pytest.approx(8.0)
    for name in ("belief", "raw"):
        merged, entry = load_mesh(out / "meshes" / f"{name}.ply"), index["meshes"][name]
        tiles = entry["tiles"]
        assert entry["merged"] and len(tiles) > 3 and sum(t["triangles"] for t in tiles) == len(merged.faces)
        assert entry["triangles"] == len(merged.faces)
        for tile in tiles:
            mesh = load_mesh(out / "meshes" / "tiles" / tile["file"])
            assert len(mesh.faces) == tile["triangles"]
            np.testing.assert_allclose(mesh.bounds, tile["bounds"])
            side = index["tile_size_m"]
            square = np.array(tile["tile"]) * side
            assert (mesh.bounds[0, :2] >= square - 0.2).all() and (mesh.bounds[1, :2] <= square + side + 0.2).all()


def test_tiles_alone_when_meshes_are_not_merged(drive, tmp_path):
    """outputs.merge_meshes false: tiles and index only; the metrics and report score and draw no mesh."""
    out = tmp_path / "run"
    metrics = _run(drive, out, outputs={"merge_meshes": False})
    index = json.loads((out / "meshes" / "tiles" / "index.json").read_text())
    assert not index["meshes"]["belief"]["merged"] and index["meshes"]["belief"]["triangles"] > 1000
    assert not (out / "meshes" / "belief.ply").exists() and "meshes" not in metrics
    assert "## Moving object segmentation" in (out / "report.md").read_text()


def test_a_crash_while_meshing_loses_no_label_pose_or_metric(drive, tmp_path):
    """The process killed by SIGSEGV when meshing starts (as Open3D did on huge volumes): labels, poses, the
    static map and metrics are already complete on disk."""
    out = tmp_path / "run"
    script = f"""
import os, signal
from mapping.datasets import open_drive
from mapping.pipeline import PipelineConfig, StaticMapPipeline, prepare_output
from tests.oracle import OraclePredictor
StaticMapPipeline._write_meshes = lambda self: os.kill(os.getpid(), signal.SIGSEGV)
config = PipelineConfig()
prepare_output({str(out)!r}, config)
StaticMapPipeline(open_drive({str(drive)!r}), {str(out)!r}, config, OraclePredictor({str(drive)!r})).run()
"""
    result = subprocess.run([sys.executable, "-c", script], cwd=Path(__file__).parents[1], capture_output=True)
    assert result.returncode == -signal.SIGSEGV
    assert len(read_kitti_poses(out / "poses_kitti.txt")) == SCANS
    assert len(list((out / "labels" / "belief").glob("*.label"))) == SCANS
    assert json.loads((out / "metrics.json").read_text())["scans"] == SCANS
    assert len(read_ply_points(out / "static_map.ply")) > 10000
    assert not (out / "meshes").exists()


def test_labels_follow_the_belief_the_scan_and_the_mask(drive, oracle_run):
    out, metrics = oracle_run
    sequence = SemanticKittiSequence(drive)
    moving = {folder: 0 for folder in LABEL_FOLDERS}
    for scan_file in sequence.scan_files:
        labels = {f: read_labels(out / "labels" / f / f"{scan_file.stem}.label") == MOVING_LABEL for f in LABEL_FOLDERS}
        assert (labels["map"] == (labels["belief"] | labels["scan"])).all()
        for folder in LABEL_FOLDERS:
            moving[folder] += int(labels[folder].sum())
    assert all(count > 0 for count in moving.values())
    mos = metrics["moving_object_segmentation"]
    assert mos["scan"]["precision"] > 99 and mos["scan"]["recall"] > 80
    assert mos["belief with delay"]["iou"] > 60 and mos["4DMOS-style"]["iou"] > 60


def test_cleaned_mesh_has_fewer_ghosts_than_raw_and_keeps_the_static_map(oracle_run):
    _, metrics = oracle_run
    meshes, static = metrics["meshes"], metrics["static_map"]
    assert meshes["raw"]["ghost_area_m2"] > 1.0
    assert meshes["belief"]["ghost_area_m2"] < 0.1 * meshes["raw"]["ghost_area_m2"]
    assert meshes["belief"]["completeness"] > meshes["raw"]["completeness"] - 2
    assert static["belief"]["static_accuracy"] > 99 and static["belief"]["dynamic_accuracy"] > 80
    assert static["raw"]["dynamic_accuracy"] == 0
    assert set(metrics["timings"]) >= {"odometry", "mos", "belief", "tsdf", "baseline", "total"}
    assert metrics["peak_memory_mb"] > 0


def test_predicting_two_scans_at_once_changes_no_output(drive, oracle_run, tmp_path):
    """The default run keeps two predictions (and the 4DMOS-style step) in flight; one at a time gives the
    same labels in every folder and the same scores."""
    out, metrics = oracle_run
    assert PipelineConfig().mos.workers == 2
    sequential = _run(drive, tmp_path / "sequential", mos={"workers": 1}, outputs={"baselines": True})
    for folder in LABEL_FOLDERS:
        for path in sorted((out / "labels" / folder).glob("*.label")):
            assert path.read_bytes() == (tmp_path / "sequential" / "labels" / folder / path.name).read_bytes()
    assert sequential["moving_object_segmentation"] == metrics["moving_object_segmentation"]
    assert sequential["static_map"] == metrics["static_map"]


def test_bad_scans_are_skipped_and_listed(drive, tmp_path):
    broken = tmp_path / "broken"
    shutil.copytree(drive, broken)
    velodyne = sorted((broken / "velodyne").glob("*.bin"))
    velodyne[3].write_bytes(velodyne[3].read_bytes()[:-6])
    np.full((50, 4), np.nan, np.float32).tofile(velodyne[5])
    velodyne[6].write_bytes(b"")
    out = tmp_path / "out"
    metrics = _run(broken, out, data={"n_scans": 8})
    assert [s["index"] for s in metrics["skipped"]] == [3, 5, 6]
    assert "not a multiple of 16" in metrics["skipped"][0]["error"]
    written = sorted(p.stem for p in (out / "labels" / "belief").glob("*.label"))
    assert written == [velodyne[i].stem for i in (0, 1, 2, 4, 7)]


def test_a_drive_without_one_readable_scan_fails_in_one_line(drive, tmp_path):
    broken = tmp_path / "broken"
    (broken / "velodyne").mkdir(parents=True)
    for i in range(3):
        (broken / "velodyne" / f"{i:06d}.bin").write_bytes(b"\x00" * 10)
    result = CliRunner().invoke(app, ["run", str(broken), "--out", str(tmp_path / "out"), "--allow-untrained"])
    assert result.exit_code == 1
    assert result.stderr.startswith("error: no readable scan") and result.stderr.count("\n") == 1


def test_run_refuses_untrained_weights_and_missing_inputs(drive, tmp_path, monkeypatch):
    monkeypatch.setattr(mos.predictor, "DEFAULT_WEIGHTS", tmp_path / "none.pt")
    with pytest.raises(DataError, match="no shipped MOS weights"):
        load_predictor(PipelineConfig().mos)
    runner = CliRunner()
    missing = runner.invoke(app, ["run", str(tmp_path / "nowhere"), "--out", str(tmp_path / "o")])
    assert missing.exit_code == 1 and "no such file or folder" in missing.output
    bad_weights = runner.invoke(app, ["run", str(drive), "--out", str(tmp_path / "o"), "--weights", str(drive)])
    assert bad_weights.exit_code == 1 and "error:" in bad_weights.output


def test_an_earlier_run_and_the_input_are_kept(drive, oracle_run):
    out, _ = oracle_run
    with pytest.raises(FileExistsError, match="--overwrite"):
        prepare_output(out, PipelineConfig())
    with pytest.raises(DataError, match="holds scans"):
        prepare_output(drive, PipelineConfig(), overwrite=True)
    assert any((drive / "labels").glob("*.label"))


def test_gt_poses_and_jump(drive, tmp_path):
    out = tmp_path / "out"
    metrics = _run(drive, out, data={"gt_poses": True, "first": 4, "n_scans": 5})
    assert metrics["scans"] == 5
    assert sorted(p.stem for p in (out / "labels" / "scan").glob("*.label")) == [f"{i:06d}" for i in range(4, 9)]
    sequence = SemanticKittiSequence(drive)
    expected = np.linalg.inv(sequence.poses[4]) @ sequence.poses[4:9]
    assert np.allclose(read_kitti_poses(out / "poses_kitti.txt"), expected, atol=1e-6)
    times, tum_poses = read_tum_poses(out / "poses_tum.txt")
    assert np.allclose(times, sequence.timestamps[4:9], atol=1e-9) and np.allclose(tum_poses, expected, atol=1e-6)


def test_poses_tum_times_are_scan_index_times_the_scan_period_without_times_txt(drive, tmp_path):
    untimed = tmp_path / "untimed"
    shutil.copytree(drive, untimed)
    (untimed / "times.txt").unlink()
    _run(untimed, tmp_path / "out", data={"first": 2, "n_scans": 3})
    assert np.allclose(read_tum_poses(tmp_path / "out" / "poses_tum.txt")[0], [0.2, 0.3, 0.4], atol=1e-9)


def test_a_kiss_icp_dataloaders_frame_timestamps_are_the_scan_times(drive):
    kitti = open_drive(drive.parent.parent, dataloader="kitti", sequence="00")
    kitti.read(3)
    assert kitti.scan_time(3) == SemanticKittiSequence(drive).timestamps[3]


def test_a_times_txt_of_another_count_is_refused(drive, tmp_path):
    short = tmp_path / "short"
    shutil.copytree(drive, short)
    (short / "times.txt").write_text("0.1\n0.2\n")
    with pytest.raises(DataError, match=f"times.txt: 2 times but .* holds {SCANS} scans"):
        open_drive(short)


def test_eval_scores_label_folders(drive, oracle_run, tmp_path):
    out, _ = oracle_run
    runner = CliRunner()
    perfect = runner.invoke(app, ["eval", str(drive / "labels"), str(drive), "--json", str(tmp_path / "s.json")])
    assert perfect.exit_code == 0, perfect.output
    assert json.loads((tmp_path / "s.json").read_text())["iou"] == 100.0
    scan = runner.invoke(app, ["eval", str(out / "labels" / "scan"), str(drive)])
    assert scan.exit_code == 0 and f"{SCANS} scans: moving IoU" in scan.output
    wrong = runner.invoke(app, ["eval", str(tmp_path), str(drive)])
    assert wrong.exit_code == 1 and "none of its .label files" in wrong.output


def test_eval_of_a_runs_label_folders_reproduces_its_metrics(drive, oracle_run, tmp_path):
    out, metrics = oracle_run
    sequence = SemanticKittiSequence(drive)
    odometry = OdometryConfig()
    cropped = sum(
        int((~within_range(sequence.scan(i)[:, :3], odometry.min_range, odometry.max_range)).sum())
        for i in range(SCANS)
    )
    assert cropped > 0  # points the pipeline never registers still count, as predicted static
    labelled = sum(int((moving_targets(sequence.labels(i)) >= 0).sum()) for i in range(SCANS))
    rows = {"scan": "scan", "belief": "belief with delay", "4dmos": "4DMOS-style"}
    for folder, row in rows.items():
        scores = tmp_path / f"{folder}.json"
        result = CliRunner().invoke(app, ["eval", str(out / "labels" / folder), str(drive), "--json", str(scores)])
        assert result.exit_code == 0, result.output
        evaluated, reported = json.loads(scores.read_text()), metrics["moving_object_segmentation"][row]
        assert {k: evaluated[k] for k in reported} == reported, folder
        assert reported["tp"] + reported["fp"] + reported["fn"] + reported["tn"] == labelled


def test_a_root_of_several_sequences_needs_a_sequence_and_a_root_of_one_runs_it(tmp_path):
    for name in ("00", "01"):
        write_sequence_scan(tmp_path / "kitti" / "sequences" / name, 0, np.ones((10, 4)))
    write_sequence_scan(tmp_path / "one" / "sequences" / "07", 0, np.ones((10, 4)))
    result = CliRunner().invoke(app, ["run", str(tmp_path / "kitti"), "--out", str(tmp_path / "out")])
    assert result.exit_code == 1
    assert result.stderr == f"error: {tmp_path / 'kitti'} holds sequences 00, 01: pass --sequence NN\n"
    assert open_drive(tmp_path / "kitti", sequence="01").folder == tmp_path / "kitti" / "sequences" / "01"
    assert open_drive(tmp_path / "one").folder == tmp_path / "one" / "sequences" / "07"


def there_and_back(drive, folder):
    """A sequence of the drive's scans forwards, then backwards to the start (labels and poses with them)."""
    source = SemanticKittiSequence(drive)
    order = [*range(len(source)), *range(len(source) - 1, -1, -1)]
    (folder / "velodyne").mkdir(parents=True)
    (folder / "labels").mkdir()
    for new, old in enumerate(order):
        name = source.scan_files[old].stem
        shutil.copy(source.scan_files[old], folder / "velodyne" / f"{new:06d}.bin")
        shutil.copy(drive / "labels" / f"{name}.label", folder / "labels" / f"{new:06d}.label")
    rows = (drive / "poses.txt").read_text().splitlines()
    (folder / "poses.txt").write_text("\n".join(rows[i] for i in order) + "\n")
    shutil.copy(drive / "calib.txt", folder / "calib.txt")
    return folder


def test_a_drive_that_comes_back_reads_its_tiles_back_and_changes_nothing(tmp_path, monkeypatch):
    """Tiles of 3.2 m and a 6 m range: the start's tiles go to disk on the way out and come back on the way
    home. Labels, poses and the static map equal those of a run that kept every tile in memory; the meshes
    have the same triangles."""
    drive = there_and_back(simulate(tmp_path / "sim", "hdl64", 16, seed=8), tmp_path / "back")
    monkeypatch.setattr("mapping.pipeline.SPILL_EVERY", 2)
    runs = {}
    for name, tile_size in (("spilled", 3.2), ("in memory", 1000.0)):
        out = tmp_path / name.replace(" ", "_")
        config = PipelineConfig.model_validate(
            {"data": {"gt_poses": True}, "odometry": {"max_range": 6.0}, "outputs": {"tile_size": tile_size}}
        )
        prepare_output(out, config)
        pipeline = StaticMapPipeline(open_drive(drive), out, config, OraclePredictor(drive))
        pipeline.run()
        runs[name] = out, pipeline
    (spilled, pipeline), (kept, _) = runs["spilled"], runs["in memory"]
    tsdf = pipeline.spills["tsdf_belief"]
    assert tsdf.written > 5 and tsdf.recalled > 5 and not (spilled / ".tiles").exists()
    for folder in ("belief", "scan", "map"):
        for path in sorted((kept / "labels" / folder).glob("*.label")):
            assert path.read_bytes() == (spilled / "labels" / folder / path.name).read_bytes()
    assert (kept / "poses_kitti.txt").read_bytes() == (spilled / "poses_kitti.txt").read_bytes()
    ours, theirs = (np.sort(read_ply_points(out / "static_map.ply"), axis=0) for out in (spilled, kept))
    np.testing.assert_allclose(ours, theirs, atol=1e-9)
    for name in ("belief", "raw"):
        ours, theirs = (load_mesh(out / "meshes" / f"{name}.ply") for out in (spilled, kept))
        assert len(ours.faces) == len(theirs.faces) > 1000
        np.testing.assert_allclose(triangle_rows(ours), triangle_rows(theirs), atol=1e-3)


def triangle_rows(mesh) -> np.ndarray:
    """(F, 9) each triangle's corners, corners and rows sorted: a mesh as a set of triangles."""
    corners = np.round(mesh.vertices[mesh.faces], 6)
    corners = corners[np.arange(len(corners))[:, None], np.lexsort(corners.transpose(2, 0, 1)[::-1], axis=1)]
    rows = corners.reshape(len(corners), 9)
    return rows[np.lexsort(rows.T[::-1])]
