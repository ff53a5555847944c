import os
import stat

import pytest

from mosmap_common import atomic_path, write_text_atomic


def test_failed_write_keeps_previous_file(tmp_path):
    target = tmp_path / "map.txt"
    write_text_atomic(target, "complete")
    with pytest.raises(RuntimeError):
        with atomic_path(target) as tmp:
            tmp.write_text("half writ")
            raise RuntimeError("crash mid-write")
    assert target.read_text() == "complete"
    assert [p.name for p in tmp_path.iterdir()] == ["map.txt"]


def test_temporary_file_keeps_target_suffix(tmp_path):
    with atomic_path(tmp_path / "mesh.ply") as tmp:
        assert tmp.suffix == ".ply" and tmp.name.startswith(".mesh.ply.tmp-")
        tmp.write_text("ply")
    assert (tmp_path / "mesh.ply").read_text() == "ply"


def test_finished_file_follows_the_umask_not_the_temporary_files_0600(tmp_path):
    previous = os.umask(0o027)
    try:
        write_text_atomic(tmp_path / "sub" / "poses.txt", "0 0 0")
    finally:
        os.umask(previous)
    assert stat.S_IMODE((tmp_path / "sub" / "poses.txt").stat().st_mode) == 0o640
