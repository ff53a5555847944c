"""`mosmap batch` on a local Ray: `mosmap run`'s outputs for every drive, a corrupt drive recorded failed,
finished drives skipped on a rerun, a killed worker retried, a half-done drive started over, drive names.

The drives are short vlp32 drives and the network is a random one saved to a weights file with a 15 m
crop (quick on a shared 2-core machine), so `mosmap run` and the batch run the very same weights.
"""

import json
import os
import signal

import pytest
import torch
import yaml
from typer.testing import CliRunner

from mapping.batch import DONE, SUMMARY, list_drives, name_drives, run_batch, run_identity, task_config
from mapping.cli import app
from mapping.pipeline import PipelineConfig, run_drive
from mapping.simulation import simulate
from mos.checkpoint import save_checkpoint
from mos.config import MOSConfig
from mos.network import MinkUNet14
from mosmap_common import DataError

SCANS = 5
# meshes of 5 scans need voxels seen twice; no report figures (they only cost time here)
CONFIG = "tsdf: {min_weight: 2}\noutputs: {report: false}\n"


@pytest.fixture(scope="module")
def campaign(tmp_path_factory):
    """Three simulated drives (two both named `drive`), one whose every scan is corrupt, weights and config."""
    root = tmp_path_factory.mktemp("campaign")
    drives = {"a": root / "site-a" / "drive", "b": root / "site-b" / "drive", "street": root / "street"}
    for seed, folder in enumerate(drives.values(), 1):
        simulate(folder, "vlp32", SCANS, seed=seed)  # a SemanticKITTI root: folder/sequences/00
    corrupt = root / "corrupt" / "velodyne"
    corrupt.mkdir(parents=True)
    for index in range(3):
        (corrupt / f"{index:06d}.bin").write_bytes(b"\x00" * 10)
    drives["corrupt"] = corrupt.parent
    torch.manual_seed(0)
    weights = save_checkpoint(root / "random.pt", MinkUNet14(), MOSConfig(max_range=15.0), {"source": "test_batch"})
    (root / "config.yaml").write_text(CONFIG)
    (root / "more.txt").write_text("# the rest of the campaign\nsite-b/drive\n\ncorrupt\n")
    return root, drives, weights


def _arguments(root, weights, out):
    drives = [str(root / "site-a" / "drive"), str(root / "street"), str(root / "more.txt")]
    return ["batch", *drives, "--out", str(out), "--config", str(root / "config.yaml"), "--weights", str(weights)]


def _rows(out):
    return {row["source"]: row for row in json.loads((out / SUMMARY).read_text())["drives"]}


def _label_files(folder):
    return {path.relative_to(folder): path.read_bytes() for path in sorted((folder / "labels").rglob("*.label"))}


def test_batch_writes_what_run_writes_records_the_corrupt_drive_and_skips_finished_drives(campaign, tmp_path):
    root, drives, weights = campaign
    out, runner = tmp_path / "out", CliRunner()
    first = runner.invoke(app, _arguments(root, weights, out))
    assert first.exit_code == 1, first.output
    assert "1 of 4 drives failed" in first.stderr
    rows = _rows(out)
    failed = rows[str(drives["corrupt"])]
    assert failed["status"] == "failed" and failed["attempts"] == 2  # --retries defaults to 1
    assert failed["error"].startswith("no readable scan in the 3 scans of corrupt (first: ")
    assert "not a multiple of 16" in failed["error"] and len(failed["errors"]) == 2
    names = {key: rows[str(path)]["drive"] for key, path in drives.items()}
    assert names["street"] == "street" and names["corrupt"] == "corrupt"
    assert names["a"].startswith("drive-") and names["b"].startswith("drive-") and names["a"] != names["b"]

    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # as the batch's task with --cpus-per-drive 1
    try:
        for key in ("a", "b", "street"):
            assert rows[str(drives[key])]["status"] == "done" and rows[str(drives[key])]["scans"] == SCANS
            reference = tmp_path / "run" / key
            config = ["--config", str(root / "config.yaml"), "--weights", str(weights)]
            ran = runner.invoke(app, ["run", str(drives[key]), "--out", str(reference), *config])
            assert ran.exit_code == 0, ran.output
            batch_out = out / names[key]
            labels = _label_files(batch_out)
            assert len(labels) == 3 * SCANS and labels == _label_files(reference)  # belief, scan, map: byte for byte
            scans = [json.loads((folder / "metrics.json").read_text())["scans"] for folder in (batch_out, reference)]
            assert scans == [SCANS, SCANS]
            assert json.loads((batch_out / DONE).read_text())["source"] == str(drives[key])
    finally:
        torch.set_num_threads(threads)

    finished = {key: (out / names[key] / DONE).stat().st_mtime_ns for key in ("a", "b", "street")}
    second = runner.invoke(app, [*_arguments(root, weights, out), "--retries", "0"])
    assert second.exit_code == 1, second.output
    rows = _rows(out)
    assert [rows[str(drives[key])]["status"] for key in ("a", "b", "street", "corrupt")] == ["skipped"] * 3 + ["failed"]
    assert {key: (out / names[key] / DONE).stat().st_mtime_ns for key in finished} == finished
    assert second.output.count("skipped") >= 3


def _killer(killed: list, after: int):
    """A batch's on_update that SIGKILLs the street drive's first attempt once it has done `after` scans (not all)
    and records how many it had done in `killed`."""

    def kill(progress):
        running = progress.running.get("street")
        if not killed and running and running["attempt"] == 1 and after <= running["done"] < running["total"]:
            os.kill(running["pid"], signal.SIGKILL)
            killed.append(running["done"])

    return kill


def test_a_killed_worker_is_retried_and_a_half_done_drive_starts_over(campaign, tmp_path):
    root, drives, weights = campaign
    out = tmp_path / "out"
    stale = out / "street" / "labels" / "belief" / "999999.label"  # what a run killed half-way left
    stale.parent.mkdir(parents=True)
    stale.write_bytes(b"\x00" * 8)
    config = PipelineConfig.model_validate({**yaml.safe_load(CONFIG), "mos": {"weights": weights}})
    killed = []
    (row,) = run_batch(name_drives([drives["street"]]), out, config, local_cpus=1, on_update=_killer(killed, 1))
    assert killed
    assert row["status"] == "done" and row["attempts"] == 2, row
    assert row["errors"][0].startswith("WorkerCrashedError")
    assert not stale.exists()
    assert len(list((out / "street" / "labels" / "belief").glob("*.label"))) == SCANS


def test_a_worker_killed_after_a_checkpoint_is_retried_from_it_to_the_same_labels(campaign, tmp_path):
    root, drives, weights = campaign
    out = tmp_path / "out"
    settings = {**yaml.safe_load(CONFIG), "mos": {"weights": weights, "threads": 1}}
    settings["outputs"] = {**settings["outputs"], "checkpoint_every": 2}
    config = PipelineConfig.model_validate(settings)
    killed = []
    (row,) = run_batch(name_drives([drives["street"]]), out, config, local_cpus=1, on_update=_killer(killed, 3))
    assert killed and row["status"] == "done" and row["attempts"] == 2, row
    metrics = json.loads((out / "street" / "metrics.json").read_text())
    assert 2 <= metrics["resumed_from_scan"] <= killed[0]
    reference = tmp_path / "reference"
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        run_drive(drives["street"], reference, config)
    finally:
        torch.set_num_threads(threads)
    assert _label_files(out / "street") == _label_files(reference)
    assert json.loads((reference / "metrics.json").read_text())["resumed_from_scan"] is None


def test_neither_another_drives_outputs_nor_the_drive_itself_are_cleared(campaign, tmp_path):
    root, drives, weights = campaign
    out = tmp_path / "out"
    (out / "street").mkdir(parents=True)
    (out / "street" / DONE).write_text(json.dumps({"source": "/elsewhere/street"}))
    config = PipelineConfig.model_validate({"mos": {"weights": weights}})
    (row,) = run_batch(name_drives([drives["street"]]), out, config)  # no drive to run: Ray never starts
    assert row["status"] == "failed" and "holds the outputs of /elsewhere/street" in row["error"]
    assert json.loads((out / "street" / DONE).read_text()) == {"source": "/elsewhere/street"}
    (row,) = run_batch(name_drives([drives["street"]]), root, config)  # OUT/street is the drive itself
    assert row["status"] == "failed" and "would clear the drive" in row["error"]
    assert (drives["street"] / "sequences" / "00" / "velodyne").is_dir()


def test_drive_lists_and_names(campaign, tmp_path):
    root, drives, _ = campaign
    listed = list_drives([root / "more.txt", drives["street"], root / "site-b" / "drive"])
    assert listed == [drives["b"], drives["corrupt"], drives["street"]]  # site-b/drive listed twice: taken once
    names = [job.name for job in name_drives([drives["a"], drives["b"], drives["street"]])]
    assert names[2] == "street" and len(set(names)) == 3
    assert names == [job.name for job in name_drives([drives["a"], drives["b"], drives["street"]])]
    bad = tmp_path / "bad.txt"
    bad.write_text(f"{drives['street']}\nnowhere\n")
    with pytest.raises(DataError, match=r"bad.txt:2: nowhere: no such file or folder"):
        list_drives([bad])
    result = CliRunner().invoke(app, ["batch", str(tmp_path / "missing"), "--out", str(tmp_path / "out")])
    assert result.exit_code == 1 and result.stderr == f"error: {tmp_path / 'missing'}: no such drive or drive list\n"
    both = CliRunner().invoke(app, ["batch", str(bad), "--out", "o", "--address", "auto", "--local-cpus", "1"])
    assert both.exit_code == 2 and "--local-cpus is for a local Ray" in both.stderr


def test_the_number_of_scans_predicted_at_once_does_not_make_a_finished_drive_run_again():
    one, two = (PipelineConfig.model_validate({"mos": {"allow_untrained": True, "workers": w}}) for w in (1, 2))
    assert task_config(one, 2).mos.workers == 1 and task_config(two, 2).mos.workers == 2
    assert run_identity(task_config(one, 2)) == run_identity(task_config(two, 2))
    coarser = one.model_validate({**one.model_dump(), "tsdf": {"voxel_size": 0.2}})
    assert run_identity(task_config(coarser, 2)) != run_identity(task_config(one, 2))
