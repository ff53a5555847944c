"""`mosmap run --resume`: a run killed mid-drive continues from its checkpoint to the outputs of one that was not."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from mapping.checkpoint import FILE, read_header
from mapping.datasets import open_drive
from mapping.io.dynamicmap import read_pcd
from mapping.pipeline import PipelineConfig, StaticMapPipeline, prepare_output, run_drive
from mapping.simulation import simulate
from mosmap_common import DataError
from tests.oracle import OraclePredictor

ROOT = Path(__file__).resolve().parents[1]
SCANS = 30
# KISS-ICP odometry; tiles of 3.2 m and a 20 m range: tiles go to disk and are read back between checkpoints.
SETTINGS = {
    "odometry": {"max_range": 20.0},
    "mos": {"workers": 2},
    "outputs": {"tile_size": 3.2, "checkpoint_every": 6, "report": False, "baselines": True},
}
RUN = """
import sys
import mapping.pipeline
from mapping.datasets import open_drive
from mapping.pipeline import PipelineConfig, StaticMapPipeline, prepare_output
from tests.oracle import OraclePredictor
drive, out, settings, resume = sys.argv[1], sys.argv[2], sys.argv[3], sys.argv[4] == "resume"
mapping.pipeline.SPILL_EVERY = 2
config = PipelineConfig.model_validate_json(settings)
pipeline = StaticMapPipeline(open_drive(drive), out, config, OraclePredictor(drive))
pipeline.resume() if resume else prepare_output(out, config)
pipeline.run()
"""


@pytest.fixture(scope="module")
def drive(tmp_path_factory):
    return simulate(tmp_path_factory.mktemp("sim") / "drive", "hdl64", SCANS, seed=8)


def _start(drive: Path, out: Path, resume: bool = False) -> subprocess.Popen:
    settings = json.dumps(SETTINGS)
    command = [sys.executable, "-c", RUN, str(drive), str(out), settings, "resume" if resume else "new"]
    return subprocess.Popen(command, cwd=ROOT, stderr=subprocess.PIPE, text=True)


def _kill_after_checkpoint(process: subprocess.Popen, checkpoint: Path, scans: int, sig=signal.SIGKILL) -> int:
    """Send `sig` to `process` once its checkpoint holds at least `scans` scans; returns how many it held."""
    deadline = time.monotonic() + 300
    while time.monotonic() < deadline:
        if checkpoint.is_file() and (done := read_header(checkpoint)["done"]) >= scans:
            os.kill(process.pid, sig)
            process.wait()
            return done
        assert process.poll() is None, process.stderr.read()
        time.sleep(0.02)
    raise AssertionError("no checkpoint within 300 s")


def _outputs(out: Path) -> dict[str, bytes]:
    files = [*(out / "labels").rglob("*.label"), out / "poses_kitti.txt", out / "poses_tum.txt"]
    return {str(path.relative_to(out)): path.read_bytes() for path in files}


@pytest.mark.parametrize("sig", [signal.SIGKILL, signal.SIGINT], ids=["SIGKILL", "Ctrl-C"])
def test_a_run_killed_mid_drive_resumes_to_the_same_labels_poses_and_scores(drive, tmp_path, sig):
    """SIGKILL: from the last checkpoint. Ctrl-C: the run stops after the scan it is on and writes a checkpoint."""
    whole, killed = tmp_path / "whole", tmp_path / "killed"
    assert _start(drive, whole).wait() == 0
    done = _kill_after_checkpoint(process := _start(drive, killed), killed / FILE, 12, sig)
    assert 12 <= done < SCANS and not (killed / "metrics.json").exists()
    if sig == signal.SIGINT:
        assert "KeyboardInterrupt" in process.stderr.read()
        assert read_header(killed / FILE)["done"] > done  # a checkpoint where it stopped, past the periodic one
    assert any((killed / ".tiles").rglob("*.npz"))  # the checkpoint lists tiles on disk
    process = _start(drive, killed, resume=True)
    assert process.wait() == 0, process.stderr.read()

    ours, theirs = _outputs(killed), _outputs(whole)
    assert len(ours) == 4 * SCANS + 2 and ours.keys() == theirs.keys()
    assert [name for name in ours if ours[name] != theirs[name]] == []  # byte for byte
    # The static points to float32 rounding: KISS-ICP's threaded sums move poses by 1e-15 from run to run.
    ours, theirs = (read_pcd(out / "mosmap_output.pcd") for out in (killed, whole))
    assert len(ours) == len(theirs) > 100_000
    np.testing.assert_allclose(ours, theirs, rtol=0, atol=1e-6)
    scores = [json.loads((out / "metrics.json").read_text()) for out in (killed, whole)]
    for key in ("moving_object_segmentation", "static_map", "scans"):
        assert scores[0][key] == scores[1][key]
    assert not (killed / FILE).exists() and not (killed / ".tiles").exists()
    assert not (killed / ".mosmap_output.pcd.body").exists()
    pipeline = StaticMapPipeline(
        open_drive(drive), whole, PipelineConfig.model_validate(SETTINGS), OraclePredictor(drive)
    )
    with pytest.raises(DataError, match=r"holds a finished run, nothing to resume; --overwrite starts again"):
        pipeline.resume()


def test_a_plain_rerun_into_an_interrupted_run_names_resume(drive, tmp_path):
    out = tmp_path / "out"
    _kill_after_checkpoint(_start(drive, out), out / FILE, 6)
    with pytest.raises(FileExistsError, match=r"interrupted after \d+ of 30 scans; pass --resume"):
        prepare_output(out, PipelineConfig())
    config = PipelineConfig.model_validate({**SETTINGS, "odometry": {"max_range": 30.0}})
    with pytest.raises(DataError, match=r"other settings: odometry\.max_range=20\.0 \(now 30\.0\)"):
        run_drive(drive, out, config, resume=True)
    other = simulate(tmp_path / "other" / "drive", "hdl64", SCANS, seed=9)  # same name and length, other scans
    with pytest.raises(
        DataError, match=r"written for drive .* first scan [0-9a-f]{12}\), not .*; resume with the same DATA"
    ):
        run_drive(other, out, PipelineConfig.model_validate(SETTINGS), resume=True)


@pytest.mark.parametrize("damage", ["truncated", "missing", "missing tile"])
def test_a_damaged_or_missing_checkpoint_is_one_line_naming_the_file_and_nothing_is_lost(drive, tmp_path, damage):
    out = tmp_path / "out"
    _kill_after_checkpoint(_start(drive, out), out / FILE, 12)
    checkpoint = out / FILE
    if damage == "truncated":
        checkpoint.write_bytes(checkpoint.read_bytes()[: checkpoint.stat().st_size // 2])
        named = checkpoint
    elif damage == "missing":  # OUT then looks like a run interrupted before its first checkpoint
        checkpoint.unlink()
        named = out
    else:
        named = next((out / ".tiles").rglob("*.npz"))
        named.unlink()
    before = {path: path.read_bytes() for path in out.rglob("*") if path.is_file()}
    config = PipelineConfig.model_validate(SETTINGS)
    pipeline = StaticMapPipeline(open_drive(drive), out, config, OraclePredictor(drive))
    with pytest.raises(DataError) as error:
        pipeline.resume()
    message = str(error.value)
    assert message.startswith(f"{named}: ") and "\n" not in message
    assert {path: path.read_bytes() for path in out.rglob("*") if path.is_file()} == before


def test_the_odometry_state_survives_a_round_trip(drive):
    """KISS-ICP's map, motion and adaptive threshold rebuilt from a checkpoint register the next scans alike (to
    1e-12: KISS-ICP's parallel sums vary in the last bits from run to run; a state left out moves poses by mm)."""
    import pickle

    from mapping.io.semantic_kitti import SemanticKittiSequence
    from mapping.odometry import Odometry

    scans = [scan[:, :3].astype(np.float64) for scan in map(SemanticKittiSequence(drive).scan, range(12))]
    odometry = Odometry()
    for points in scans[:8]:
        odometry.register(points)
    copy = pickle.loads(pickle.dumps(odometry))
    assert copy.kiss.adaptive_threshold.get_threshold() == odometry.kiss.adaptive_threshold.get_threshold()
    assert np.array_equal(copy.poses, odometry.poses)
    for points in scans[8:]:
        np.testing.assert_allclose(odometry.register(points).pose, copy.register(points).pose, atol=1e-12)
