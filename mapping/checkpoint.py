"""A run's checkpoint: what `mosmap run` holds between scans, so that `--resume` continues where a run stopped.

OUT/.checkpoint.pkl is two pickles in one file, written atomically: a small header (format, scans done and in
all, the drive, the settings that decide the results), which `read_header` reads alone, then the state (the
pipeline's stores, buffers and scores; `StaticMapPipeline.CHECKPOINTED`). Tiles on disk that the state lists
stay until the next checkpoint is written (mapping.spill). Pickle runs code on load: resume only OUTs your runs
wrote.
"""

from __future__ import annotations

import pickle
from pathlib import Path

from mosmap_common import DataError, atomic_path

FORMAT = "mosmap-run-checkpoint-v1"
FILE = ".checkpoint.pkl"
# How a run executes, not what it computes: a resumed run may change these.
EXECUTION_FIELDS = frozenset(
    {
        "mos.workers",
        "mos.threads",
        "mos.device",
        "tsdf.threads",
        "odometry.max_num_threads",
        "outputs.report",
        "outputs.checkpoint_every",
    }
)


def settings_of(config) -> dict[str, object]:
    """A PipelineConfig's fields that decide a run's results, by dotted name (JSON values)."""
    return {
        f"{section}.{name}": value
        for section, fields in config.model_dump(mode="json").items()
        for name, value in fields.items()
        if f"{section}.{name}" not in EXECUTION_FIELDS
    }


def write_checkpoint(path: Path, header: dict, state: dict) -> None:
    """Write `header` then `state` to `path` atomically: a crash while writing keeps the previous checkpoint."""
    with atomic_path(path) as tmp, open(tmp, "wb") as file:
        pickle.dump({"format": FORMAT, **header}, file, protocol=pickle.HIGHEST_PROTOCOL)
        pickle.dump(state, file, protocol=pickle.HIGHEST_PROTOCOL)


def read_header(path: Path) -> dict:
    """The header alone; DataError naming the file when it is missing, damaged or of another format."""
    return _read(path, with_state=False)[0]


def read_checkpoint(path: Path) -> tuple[dict, dict]:
    """(header, state); DataError naming the file when it is missing, damaged or of another format."""
    return _read(path, with_state=True)


def _read(path: Path, with_state: bool) -> tuple[dict, dict | None]:
    if not path.is_file():
        raise DataError(f"{path}: no checkpoint to resume from; run without --resume (--overwrite starts again)")
    try:
        with open(path, "rb") as file:
            header = pickle.load(file)
            if not isinstance(header, dict) or header.get("format") != FORMAT:
                raise ValueError(f"not a {FORMAT} file")
            state = pickle.load(file) if with_state else None
    except (OSError, EOFError, ValueError, TypeError, AttributeError, ImportError, pickle.UnpicklingError) as error:
        problem = str(error).splitlines()[0] if str(error) else type(error).__name__
        raise DataError(f"{path}: damaged checkpoint ({problem}); rerun with --overwrite to start again") from None
    return header, state


def check_resumable(path: Path, header: dict, drive: dict, settings: dict) -> None:
    """DataError naming the checkpoint when it was written for another drive or with other settings."""
    if header["drive"] != drive:
        was, now = header["drive"], drive
        raise DataError(
            f"{path}: written for drive {was['name']} ({was['scans']} scans, first scan {was['first_scan'][:12]}), "
            f"not {now['name']} ({now['scans']} scans, first scan {now['first_scan'][:12]}); resume with the same DATA"
        )
    changed = sorted(
        k for k in settings.keys() | header["settings"].keys() if settings.get(k) != header["settings"].get(k)
    )
    if changed:
        was = ", ".join(f"{k}={header['settings'].get(k)!r} (now {settings.get(k)!r})" for k in changed)
        raise DataError(f"{path}: written with other settings: {was}; resume with the same options")
