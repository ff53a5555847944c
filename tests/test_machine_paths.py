"""No file of the checkout names a folder of the machine it was made on: home folders, /work, /root, pytest's
temporary folders. Such paths mean nothing elsewhere (documents and examples use paths relative to the
checkout or the data folder) and say where someone's files were."""

import re
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
# Spelled in pieces so that this file does not name them itself.
MACHINE_PATHS = ["/" + "work/", "/" + "root/", "/" + "home/", "/" + "Users/", "/" + "tmp/pytest", "C:" + "\\Users\\"]
PATTERN = re.compile("|".join(re.escape(p) for p in MACHINE_PATHS))
BINARY_PATTERN = re.compile(PATTERN.pattern.encode())
ALLOWED: dict[str, str] = {}  # file -> why it must name a machine path; none does today


def checkout_files() -> list[str]:
    """The tracked files and those git would add (not ignored), relative to the checkout."""
    try:
        listed = subprocess.run(
            ["git", "ls-files", "-z", "--cached", "--others", "--exclude-standard"],
            cwd=ROOT,
            capture_output=True,
            check=True,
        ).stdout
    except (OSError, subprocess.CalledProcessError):
        pytest.skip("not a git checkout")
    return [name for name in listed.decode().split("\0") if name]


def machine_paths(data: bytes) -> list[str]:
    """Where `data` names a machine path: 'line: text' for text, 'byte offset: bytes' for a binary file (e.g. the
    pickled provenance of a checkpoint, which torch stores uncompressed)."""
    if b"\0" in data[:8192]:
        return [f"byte {m.start()}: {data[m.start() : m.start() + 80]!r}" for m in BINARY_PATTERN.finditer(data)]
    lines = data.decode(errors="replace").splitlines()
    return [f"{number}: {line.strip()[:160]}" for number, line in enumerate(lines, 1) if PATTERN.search(line)]


def test_the_pattern_finds_machine_paths_in_text_and_binary_files():
    assert machine_paths(b"ok\nrun python -m tools.ship_weights /" + b"work/runs/best.pt\n") == [
        "2: run python -m tools.ship_weights /" + "work/runs/best.pt"
    ]
    assert machine_paths(b"\0\x80PK" + b"/" + b"home/me/data") == ["byte 4: b'/" + "home/me/data'"]
    assert machine_paths(b"../shared/data/kitti_city_22 and mos/weights/default.pt\n") == []


def test_no_file_of_the_checkout_names_a_machine_path():
    hits = []
    for name in checkout_files():
        path = ROOT / name
        if name in ALLOWED or not path.is_file():  # a file deleted in the work tree, or a submodule
            continue
        hits += [f"{name}:{where}" for where in machine_paths(path.read_bytes())]
    assert not hits, "machine paths in the checkout (use paths relative to it or to the data folder):\n" + "\n".join(
        hits
    )
