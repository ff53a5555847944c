"""MOS training: replayed samples match the pipeline's local map, the cache, and `mosmap train` end to end."""

import hashlib
import json
import shutil

import numpy as np
import pytest
import torch
from scipy.spatial import cKDTree
from typer.testing import CliRunner

import mapping.training_data as training_data
from mapping.cli import app
from mapping.io.semantic_kitti import SemanticKittiSequence, is_moving, moving_targets, read_labels, write_labels
from mapping.local_map import LocalMap
from mapping.odometry import Odometry, OdometryConfig, transform
from mapping.simulation import simulate
from mos import MOSConfig, ScanToMapMOS
from mos.checkpoint import drive_record, load_checkpoint, save_checkpoint
from mos.metrics import IGNORE, MOVING, STATIC_MOVABLE, IoUCounts
from mos.network import MinkUNet14
from mos.train import AugmentConfig, TrainConfig, augment, train


@pytest.fixture(scope="module")
def drives(tmp_path_factory):
    root = tmp_path_factory.mktemp("drives")
    simulate(root / "a", "vlp32", 10, seed=6)  # a drive with traffic (some seeds draw nearly empty streets)
    simulate(root / "b", "vlp32", 6, seed=4)
    return root


@pytest.fixture(scope="module")
def replayed(drives, tmp_path_factory):
    return training_data.load_replayed(SemanticKittiSequence(drives / "a"), tmp_path_factory.mktemp("cache"))


def _same_points(a: np.ndarray, b: np.ndarray) -> bool:
    """Whether every point of a has one of b within 1 mm and back (float32 vs float64 copies)."""
    if len(a) == 0 or len(b) == 0:
        return len(a) == len(b)
    return max(cKDTree(b).query(a)[0].max(), cKDTree(a).query(b)[0].max()) < 1e-3


@pytest.mark.parametrize("drive, max_range", [("a", 100.0), ("b", 20.0)])  # 20 m: prunes drop earlier scans' points
def test_samples_hold_the_local_map_as_the_pipeline_has_it_before_each_scan(drives, tmp_path, drive, max_range):
    sequence, config = SemanticKittiSequence(drives / drive), OdometryConfig(max_range=max_range)
    replayed = training_data.load_replayed(sequence, tmp_path, config)
    odometry, local_map = Odometry(config), LocalMap.from_config(config)
    for index in range(len(sequence)):
        scan = sequence.scan(index)
        result = odometry.register(scan[:, :3])
        sample = replayed.sample(index)
        before, stamps = local_map.points_and_timestamps()
        expected = transform(before, np.linalg.inv(result.pose))
        assert len(sample.map_xyz) == len(expected)
        assert _same_points(sample.map_xyz, expected)
        assert sorted(sample.map_scan.tolist()) == sorted(stamps.tolist())
        assert np.allclose(sample.scan_xyz, result.points, atol=1e-4)
        labels = read_labels(sequence.label_file(index))[result.kept]
        assert ((sample.scan_targets == MOVING) == is_moving(labels)).all()
        local_map.add(result.map_points, index)
        local_map.prune(result.position)


def test_map_targets_are_the_labels_of_the_points_they_came_from(replayed):
    sample = replayed.sample(len(replayed) - 1)
    assert (sample.map_targets == MOVING).any() and (sample.map_targets != MOVING).any()
    moving_scan = [replayed.sample(i) for i in range(len(replayed) - 1)]
    moving_share = np.mean(np.concatenate([s.scan_targets == MOVING for s in moving_scan]))
    assert 0.2 * moving_share < np.mean(sample.map_targets == MOVING) < 5 * moving_share


def test_nearest_scan_point_is_the_kd_trees_for_copies_duplicates_and_other_points():
    rng = np.random.default_rng(6)
    points = rng.uniform(-50, 50, (2000, 3))
    points[:2] = [[0.0, 1.0, 2.0], [-0.0, 1.0, 2.0]]  # equal coordinates, different bits
    points[5] = points[4]
    queries = np.concatenate([points[rng.choice(2000, 500)], points[:6], rng.uniform(-50, 50, (100, 3))])
    expected = cKDTree(points).query(queries)[1]
    assert np.array_equal(training_data._nearest(points, queries), expected)


def test_cache_is_reused_and_rebuilt_when_a_label_file_changes(drives, tmp_path, monkeypatch):
    sequence = SemanticKittiSequence(drives / "b")
    first = training_data.load_replayed(sequence, tmp_path)
    calls = []
    real_replay = training_data.replay
    monkeypatch.setattr(training_data, "replay", lambda *a, **k: calls.append(1) or real_replay(*a, **k))
    again = training_data.load_replayed(sequence, tmp_path)
    assert calls == [] and np.array_equal(first.map_xyz, again.map_xyz)
    label_file = sequence.label_file(2)
    labels = read_labels(label_file)
    labels[:5] = 0
    write_labels(label_file, labels)
    rebuilt = training_data.load_replayed(sequence, tmp_path)
    assert calls == [1] and (rebuilt.sample(2).scan_targets[:5] == IGNORE).sum() > 0
    assert len(list(tmp_path.glob("*.npz"))) == 2


def test_parked_cars_and_standing_people_are_static_for_scores_and_marked_for_the_loss():
    labels = np.array([9, 10, 252, 30 | (7 << 16), 0], dtype=np.uint32)  # world, parked car, moving car, person, none
    targets = moving_targets(labels, movable=True)
    assert targets.tolist() == [0, STATIC_MOVABLE, MOVING, STATIC_MOVABLE, IGNORE]
    assert moving_targets(labels).tolist() == [0, 0, MOVING, 0, IGNORE]
    counts = IoUCounts()
    counts.add(np.array([False, True, True, False, True]), targets)
    assert (counts.tp, counts.fp, counts.fn, counts.tn) == (1, 1, 0, 2)


def test_augmentation_keeps_labels_with_their_points(replayed):
    sample = replayed.sample(5)
    out = augment(sample, np.random.default_rng(0), TrainConfig().augment)
    assert len(out.scan_xyz) == len(out.scan_targets) > 0 and len(out.map_xyz) == len(out.map_targets)
    assert len(out.scan_xyz) < len(sample.scan_xyz)
    half = np.ptp(out.scan_xyz[:, :2], axis=0).max() / 2
    assert half < 1.2 * 1.5 * 25  # a box crop of about +-15 m, scaled and rotated


@pytest.mark.parametrize("max_range, simulated", [(100.0, True), (20.0, True), (100.0, False)])
def test_drive_start_samples_hold_the_map_a_drive_starting_there_would_have(drives, tmp_path, max_range, simulated):
    """history k rebuilds the map from the last k scans alone: a drive's start, not the few points a late scan
    left in the full map; with all scans before it (a drive from scan 0) it is the replayed map itself, pruned
    (20 m) and labelled (exact copies, or without agents.json the real-data voxel vote) the same way."""
    folder = drives / "a"
    if not simulated:
        folder = tmp_path / "real"
        shutil.copytree(drives / "a", folder, ignore=shutil.ignore_patterns("agents.json"))
    replayed = training_data.load_replayed(SemanticKittiSequence(folder), tmp_path, OdometryConfig(max_range=max_range))
    full, whole = replayed.sample(8), replayed.sample(8, history=8)
    assert len(whole.map_xyz) == len(full.map_xyz) and _same_points(whole.map_xyz, full.map_xyz)
    assert sorted(whole.map_scan.tolist()) == sorted(full.map_scan.tolist())
    _, nearest = cKDTree(full.map_xyz).query(whole.map_xyz)
    assert np.mean(whole.map_targets == full.map_targets[nearest]) > 0.999  # float32 storage on a voxel face
    assert (whole.map_targets == MOVING).any() or max_range < 100  # agents in the map, not all static

    start = replayed.sample(8, history=2)
    assert set(start.map_scan.tolist()) == {6, 7}
    assert np.array_equal(start.scan_xyz, full.scan_xyz) and np.array_equal(start.scan_targets, full.scan_targets)
    late = full.map_xyz[full.map_scan >= 6]  # what scans 6-7 added to voxels scans 0-5 had not filled
    assert cKDTree(start.map_xyz).query(late)[0].max() < 1e-3 and len(start.map_xyz) > len(late)
    with pytest.raises(ValueError, match="at least 1 scan"):
        replayed.sample(8, history=0)


def test_moving_crops_centre_on_moving_points(replayed):
    samples = map(replayed.sample, range(len(replayed)))
    sample = next((s for s in samples if 0 < (s.scan_targets == MOVING).mean() < 0.05), None)
    assert sample is not None, "the fixture drive has no scan with a few moving points"
    small = {"crop_mean": 2.0, "crop_std": 0.0, "keep_min": 1.0, "beam_dropout_max": 0.0}

    def crops_with_moving(prob: float) -> int:
        config = AugmentConfig(moving_crop_prob=prob, **small)
        return sum(
            (augment(sample, np.random.default_rng(seed), config).scan_targets == MOVING).any() for seed in range(40)
        )

    never, half, always = crops_with_moving(0.0), crops_with_moving(0.5), crops_with_moving(1.0)
    assert always == 40 and never < 20 and never < half < 40


def _weights(path):
    return torch.load(path, map_location="cpu", weights_only=True)["state_dict"]


TINY = TrainConfig(
    lr=3e-3,
    batch_size=1,
    epoch_samples=6,
    max_steps=14,
    val_samples=1,
    seed=5,
    min_moving_ratio=0.0,
    augment=AugmentConfig(crop_mean=6.0, crop_std=0.0),
    mos=MOSConfig(max_range=20.0),
)


def _split_and_straight(replayed, tmp_path, config, **start):
    """last.pt weights of 2 steps resumed to 4 (tmp_path/split) and of 4 steps straight (tmp_path/straight)."""
    four = config.model_copy(update={"max_steps": 4})
    train([replayed], [replayed], tmp_path / "split", config.model_copy(update={"max_steps": 2}), **start)
    train([replayed], [replayed], tmp_path / "split", four, resume=True)
    train([replayed], [replayed], tmp_path / "straight", four, **start)
    return _weights(tmp_path / "split" / "last.pt"), _weights(tmp_path / "straight" / "last.pt")


def test_training_lowers_the_loss_is_deterministic_and_resumes(replayed, tmp_path):
    losses = []
    train([replayed], [replayed], tmp_path / "full", TINY, on_step=lambda u: "loss" in u and losses.append(u["loss"]))
    steps = [x for x in losses if x == x]
    assert len(steps) >= 10 and np.mean(steps[-4:]) < np.mean(steps[:4])
    model = ScanToMapMOS.from_checkpoint(tmp_path / "full" / "best.pt")
    sample = replayed.sample(4)
    scan_logits, map_logits = model.predict(sample.scan_xyz, sample.map_xyz, sample.map_scan)
    assert scan_logits.shape == (len(sample.scan_xyz),) and map_logits.shape == (len(sample.map_xyz),)

    short = TINY.model_copy(update={"epoch_samples": 3})
    split, straight = _split_and_straight(replayed, tmp_path, short)
    assert all(torch.equal(split[k], straight[k]) for k in straight)
    state = torch.load(tmp_path / "split" / "train_state.pt", weights_only=False)
    assert state["counters"]["step"] == 4 and state["counters"]["epoch"] == 1
    last, best = (load_checkpoint(tmp_path / "split" / name)[2] for name in ("last.pt", "best.pt"))
    assert best["step"] == 3 and best["validated_at"] == {"step": 3, "epoch": 1}
    assert last["step"] == 4 and last["validated_at"] == {"step": 3, "epoch": 1}  # weights newer than their score
    assert json.dumps(last["validation"]) == json.dumps(best["validation"])  # NaN-safe equality
    assert best["validation"]["samples"] == 1

    shown = []
    five = short.model_copy(update={"max_steps": 5})
    train([replayed], [replayed], tmp_path / "split", five, resume=True, on_step=shown.append)
    assert json.dumps(shown[0]) == json.dumps({"step": 3, "epoch": 1, "val": best["validation"]})  # before step 5


def test_weight_average_is_what_is_checkpointed_and_it_resumes_recording_the_weights_it_started_from(
    replayed, tmp_path
):
    earlier = {"source": "mosmap train", "step": 7, "train": ["old-drive"], "val": ["v"]}
    start = save_checkpoint(tmp_path / "start.pt", MinkUNet14(), TINY.mos, earlier)
    decay = 0.75
    averaged = TINY.model_copy(update={"epoch_samples": 3, "max_steps": 1, "ema_decay": decay})
    train([replayed], [replayed], tmp_path / "one", averaged, init_weights=start)
    before, after = _weights(start), torch.load(tmp_path / "one" / "train_state.pt", weights_only=False)["network"]
    kept = _weights(tmp_path / "one" / "last.pt")
    floats = [k for k in kept if kept[k].is_floating_point()]
    assert any(not torch.equal(before[k], after[k]) for k in floats)  # one step moved the raw weights
    assert all(torch.allclose(kept[k], decay * before[k] + (1 - decay) * after[k], atol=1e-6) for k in floats)

    split, straight = _split_and_straight(replayed, tmp_path, averaged, init_weights=start)
    assert all(torch.equal(split[k], straight[k]) for k in straight)
    resumed = load_checkpoint(tmp_path / "split" / "last.pt")[2]  # resumed without init_weights
    assert resumed["step"] == 4 and resumed["train"] == ["old-drive"]
    sha256 = hashlib.sha256(start.read_bytes()).hexdigest()
    assert resumed["started_from"] == {"file": "start.pt", "sha256": sha256}  # by name and hash, not its path
    assert resumed["runs"] == [{"file": "start.pt", "sha256": sha256, "source": "mosmap train", "step": 7}]


def test_a_run_resumed_right_after_an_epochs_checkpoint_ends_as_the_run_straight_through(replayed, tmp_path):
    three = TINY.model_copy(update={"epoch_samples": 3, "max_steps": 3})  # stops as epoch 1 is validated and saved
    five = three.model_copy(update={"max_steps": 5})
    train([replayed], [replayed], tmp_path / "split", three)
    assert torch.load(tmp_path / "split" / "train_state.pt", weights_only=False)["counters"]["epoch_step"] == 0
    train([replayed], [replayed], tmp_path / "split", five, resume=True)
    train([replayed], [replayed], tmp_path / "straight", five)
    split, straight = _weights(tmp_path / "split" / "last.pt"), _weights(tmp_path / "straight" / "last.pt")
    assert all(torch.equal(split[k], straight[k]) for k in straight)
    assert (tmp_path / "split" / "history.jsonl").read_text() == (tmp_path / "straight" / "history.jsonl").read_text()


def test_cli_trains_writes_config_and_refuses_a_missing_or_ambiguous_resume(drives, tmp_path):
    runner = CliRunner()
    out = tmp_path / "run"
    config = tmp_path / "train.yaml"
    config.write_text("val_samples: 1\naugment: {crop_mean: 5.0}\nmos: {max_range: 15.0}\n")
    data = ["train", str(drives / "a"), "--val", str(drives / "b"), "--out", str(out), "--config", str(config)]
    args = [*data, "--batch-size", "1", "--epoch-samples", "2", "--max-steps", "2"]
    result = runner.invoke(app, args)
    assert result.exit_code == 0, result.output
    assert {"best.pt", "last.pt", "train_state.pt", "config.yaml", "history.jsonl"} <= {p.name for p in out.iterdir()}
    assert "crop_mean: 5.0" in (out / "config.yaml").read_text()
    provenance = load_checkpoint(out / "last.pt")[2]  # drives by what regenerates them, not by this machine's paths
    assert provenance["train_drives"] == provenance["train"] == [drive_record(drives / "a" / "sequences" / "00")]
    simulator = json.loads((drives / "b" / "sequences" / "00" / "agents.json").read_text())["simulator"]
    assert simulator.startswith("mosmap ")
    assert provenance["val_drives"] == [
        {"sensor": "vlp32", "seed": 4, "scans": 6, "layout": "grid", "simulator": simulator}
    ]
    resumed = runner.invoke(app, [*args[:-2], "--max-steps", "3", "--resume"])
    assert resumed.exit_code == 0, resumed.output
    assert "epoch 1 step 2: val IoU scan" in resumed.output  # the resumed run's last validation, shown at once
    assert torch.load(out / "train_state.pt", weights_only=False)["counters"]["step"] == 3
    again = runner.invoke(app, args)
    assert again.exit_code == 2 and "pass --resume" in again.output
    missing = runner.invoke(app, [*args, "--resume", "--out", str(tmp_path / "none")])
    assert missing.exit_code == 1 and "nothing to resume" in missing.output
    both = runner.invoke(app, [*args, "--resume", "--init-weights", str(out / "best.pt")])
    assert both.exit_code == 2 and "pass one of the two" in both.output  # the weights would be ignored
    bad = runner.invoke(app, ["train", str(tmp_path), "--val", str(drives / "b"), "--out", str(out)])
    assert bad.exit_code == 1 and "neither a SemanticKITTI root" in bad.output


def test_cli_refuses_a_drive_that_is_both_a_training_and_a_validation_drive(drives, tmp_path):
    out = tmp_path / "run"
    same_drive = drives / "b" / ".." / "a"  # the root of training drive a/sequences/00, spelled another way
    args = ["train", str(drives / "a"), "--val", str(drives / "b"), "--val", str(same_drive), "--out", str(out)]
    result = CliRunner().invoke(app, args)
    assert result.exit_code == 2
    assert result.stderr == (
        f"error: {drives / 'a' / 'sequences' / '00'} is both a training and a validation drive "
        "(repeat --val for each validation drive: --val A --val B)\n"
    )
    assert not out.exists()
