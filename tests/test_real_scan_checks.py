"""The real-scan checks' helpers (tools.real_scan_checks)."""

import numpy as np

from mapping.io.semantic_kitti import read_labels, read_scan, write_labels, write_scan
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
