"""The real-scan checks' helpers (tools.real_scan_checks)."""

import os
import subprocess
import sys

import numpy as np

from mapping.io.semantic_kitti import read_labels, read_scan, write_labels, write_scan
from tools.parity import DATA, ROOT
from tools.real_scan_checks import reversed_drive


def test_a_drive_played_backwards_keeps_each_scan_with_its_labels(tmp_path):
    folder = tmp_path / "drive"
    (folder / "velodyne").mkdir(parents=True)
    (folder / "labels").mkdir()
    for k in range(4):
        write_scan(folder / "velodyne" / f"{k:06d}.bin", np.full((k + 1, 4), k, dtype=np.float32))
        if k < 2:
            write_labels(folder / "labels" / f"{k:06d}.label", np.full(k + 1, 250 + k, dtype=np.uint32))
    backwards = reversed_drive(folder, tmp_path / "backwards")
    assert [len(read_scan(backwards / "velodyne" / f"{k:06d}.bin")) for k in range(4)] == [4, 3, 2, 1]
    assert sorted(p.name for p in (backwards / "labels").iterdir()) == ["000002.label", "000003.label"]
    assert read_labels(backwards / "labels" / "000003.label").tolist() == [250]


def test_missing_real_scans_or_weights_fail_with_one_line_naming_them(tmp_path):
    def check(*args, data=tmp_path):
        env = {**os.environ, "MOSMAP_DATA": str(data)}
        done = subprocess.run(
            [sys.executable, "-m", "tools.real_scan_checks", *args], capture_output=True, text=True, env=env, cwd=ROOT
        )
        assert done.returncode == 2 and "Traceback" not in done.stderr
        return done.stderr.strip().splitlines()[-1]

    assert str(tmp_path / "kitti_odometry_00_first6") in check("--labelled-only")
    assert "kitti_city_22" in check()
    assert "no weights file" in check("--labelled-only", "--weights", str(tmp_path / "x.pt"), data=DATA)
