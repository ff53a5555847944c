"""What `mapping`, `mos` and `belief` all use: the bad-file error, atomic writes, the range-crop rule.

It lives outside the three packages because `mos` and `belief` never import `mapping` (the dependency
rule), and needs nothing beyond numpy and the standard library, so every package may import it cheaply.

Bad files: every reader raises `DataError` (a ValueError) for a file that is missing, malformed or
inconsistent, with a one-line message that names the file and the problem; subclasses (e.g.
`mos.checkpoint.CheckpointError`) say which kind of file.

Atomic writes: a writer writes a temporary file beside the target and renames it over the target, so a
crash never leaves half a file, and the finished file gets the permissions the umask allows (mkstemp's
0600 would outlive the rename).

Range: a point is within range when min_range < |p| < max_range (metres from the sensor, both strict),
KISS-ICP's crop. The odometry and the MOS crop use `within_range`; the local map and the belief prune
by the same rule, applied to the voxel centre (`belief.voxel_hash.VoxelHash.rows_beyond`).
"""

import contextlib
import os
import tempfile
from collections.abc import Iterator
from pathlib import Path

import numpy as np


class DataError(ValueError):
    """A file is missing, malformed or inconsistent; the message names the file and the problem."""


def existing_file(path: str | os.PathLike, what: str) -> Path:
    """`path` as a Path, or a DataError naming it when there is no such file (`what`: 'scan', 'label', ...)."""
    path = Path(path)
    if not path.is_file():
        raise DataError(f"{path}: {what} file not found")
    return path


def _umask() -> int:
    """The process umask (read by setting and restoring it)."""
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike, suffix: str | None = None) -> Iterator[Path]:
    """Yield a temporary path in the target's folder (created if missing); on success it is renamed onto `path`.

    A crash or an exception inside the block leaves any existing `path` untouched and removes the
    temporary file. `suffix` defaults to the target's own suffix, so writers that pick a format from
    the file name (Open3D, trimesh, numpy) still work.
    """
    target = Path(path)
    target.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp_name = tempfile.mkstemp(
        prefix=f".{target.name}.tmp-", suffix=target.suffix if suffix is None else suffix, dir=target.parent
    )
    os.close(fd)
    tmp = Path(tmp_name)
    try:
        yield tmp
        if tmp.exists():
            os.chmod(tmp, 0o666 & ~_umask())
        os.replace(tmp, target)
    finally:
        tmp.unlink(missing_ok=True)


def write_bytes_atomic(path: str | os.PathLike, data: bytes) -> None:
    """Write `data` to `path` atomically."""
    with atomic_path(path) as tmp:
        tmp.write_bytes(data)


def write_text_atomic(path: str | os.PathLike, text: str) -> None:
    """Write `text` (UTF-8) to `path` atomically."""
    write_bytes_atomic(path, text.encode("utf-8"))


def strict_json(value):
    """`value` with every NaN or infinite float (numpy's too) replaced by None: strict JSON has neither."""
    if isinstance(value, float | np.floating):
        return float(value) if np.isfinite(value) else None
    if isinstance(value, dict):
        return {k: strict_json(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [strict_json(v) for v in value]
    return value


def write_json_atomic(path: str | os.PathLike, document) -> None:
    """Write `document` as strict JSON (NaN and infinity as null), indented, atomically."""
    import json

    write_text_atomic(path, json.dumps(strict_json(document), indent=1, allow_nan=False) + "\n")


def within_range(points: np.ndarray, min_range: float, max_range: float | None) -> np.ndarray:
    """(N,) bool: min_range < |p| < max_range for (N,3) points in metres from the sensor (None: no upper limit).

    |p| is the Euclidean norm, as KISS-ICP's preprocessing compares it, so the odometry keeps exactly the
    points KISS-ICP keeps.
    """
    ranges = np.sqrt(np.einsum("ij,ij->i", points, points))
    keep = ranges > min_range
    if max_range is not None:
        keep &= ranges < max_range
    return keep


def set_thread_count(threads: int | None) -> None:
    """torch's and numba's CPU threads for the calling thread (None: leave them). Under OpenMP both counts
    belong to the thread, and a numba parallel call sets OpenMP's to numba's, which torch then takes: so
    both are set, and each worker thread sets its own."""
    if threads is None:
        return
    import numba
    import torch

    torch.set_num_threads(threads)
    numba.set_num_threads(min(threads, numba.config.NUMBA_NUM_THREADS))


def numba_is_threadsafe() -> bool:
    """Whether numba's parallel kernels may run from several threads at once: its OpenMP and TBB layers
    allow it, the workqueue layer (where neither is installed) aborts the process."""
    import numba
    from numba.np.ufunc import parallel

    parallel._launch_threads()  # numba's own start of its threading layer, run before a first parallel call
    return numba.threading_layer() != "workqueue"


def resident_mb() -> float:
    """This process's resident memory now, MB (Linux /proc; elsewhere the peak so far)."""
    try:
        pages = int(Path("/proc/self/statm").read_text().split()[1])
        return pages * os.sysconf("SC_PAGE_SIZE") / 2**20
    except (OSError, ValueError, IndexError):
        import resource

        return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def release_free_memory() -> None:
    """Hand the C heap's free pages back to the system (glibc's malloc_trim; nothing elsewhere).

    A long run frees many scan-sized arrays (a few MB each, below glibc's mmap threshold once large arrays
    have raised it), and glibc keeps their pages: resident memory then climbs although the run's data does not.
    """
    import ctypes
    import ctypes.util

    name = ctypes.util.find_library("c")
    if name is not None:
        trim = getattr(ctypes.CDLL(name), "malloc_trim", None)
        if trim is not None:
            trim(0)
