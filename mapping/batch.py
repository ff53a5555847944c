"""`mosmap batch`: many drives through `mosmap run`'s pipeline, one Ray task a drive, resumable, fault-tolerant.

A drive is sequential (odometry, belief and TSDF carry state from scan to scan), so the unit of parallel
work is a drive. Ray runs the same tasks on this machine (a local Ray started here, no setup) and on an
existing cluster (`address`), so a campaign of hundreds of drives spreads over its nodes unchanged.

- Each drive is one task with `num_cpus=cpus_per_drive` in a fresh worker process (`max_calls=1`: the
  drive's peak memory is its own and nothing carries over between drives); it predicts up to that many
  scans at once (`task_config`), each on `mos.threads`, and the odometry's "all cores" becomes that
  count, so a node runs cores / cpus_per_drive drives at once.
- The task calls `mapping.pipeline.run_drive`, the function `mosmap run` calls, into OUT/<name>/, then
  writes OUT/<name>/done.json, atomically and last, with the source, the config's hash and the weights'.
- Resume: a drive whose done.json matches source, config and weights is skipped; a run killed half-way
  continues from its checkpoint (`mosmap run --resume`) where that matches the drive and config; whatever
  else is in OUT/<name> (another config or weights, a damaged checkpoint) is removed and the drive starts over.
- Faults: a task that raises or whose worker dies is submitted again, up to `retries` more times, then
  the drive is recorded failed with its error while the others go on. Retries are counted here, not by
  Ray's max_retries, so that batch.json lists every attempt's error.
- Names: a drive's folder (or file) name; drives of one batch that share a name each get `-` and the
  first 8 hex digits of the SHA-256 of their absolute path (the same on every rerun); batch.json maps each
  name to its source. A done.json of another source under the same name is never overwritten: that
  drive fails instead.

On a cluster the drive paths, the weights and OUT must be the same paths on every node (shared storage),
and every node needs this mosmap installed.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import resource
import shutil
import socket
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path

from mapping.checkpoint import FILE as CHECKPOINT_FILE
from mapping.pipeline import PipelineConfig, load_predictor, run_drive
from mosmap_common import DataError, set_thread_count, write_json_atomic

DONE = "done.json"
SUMMARY = "batch.json"
LIST_SUFFIX = ".txt"
POLL_S = 0.25
LOCAL_OBJECT_STORE_BYTES = 128 * 2**20  # tasks pass only configs and small records
FIGURES = ("scans", "hz", "wall_s", "cpu_s", "peak_memory_mb", "node")


@dataclass(frozen=True)
class DriveJob:
    """One drive of a batch: `source` (absolute path) is processed into OUT/<name>/."""

    name: str
    source: Path


def _absolute(path: Path) -> Path:
    """`path` from /, `~` expanded and `..` folded, symlinks kept (their names are the drives' names)."""
    return Path(os.path.abspath(path.expanduser()))


def _listed(list_file: Path) -> list[Path]:
    """The drives a list file names, one a line; blank lines and `#` comments skipped, relative to its folder."""
    try:
        lines = list_file.read_text().splitlines()
    except (OSError, UnicodeDecodeError) as error:
        raise DataError(f"{list_file}: not a readable drive list ({error})") from None
    drives = []
    for number, line in enumerate(lines, 1):
        entry = line.strip()
        if not entry or entry.startswith("#"):
            continue
        path = _absolute(list_file.parent / Path(entry).expanduser())
        if not path.exists():
            raise DataError(f"{list_file}:{number}: {entry}: no such file or folder")
        drives.append(path)
    return drives


def list_drives(arguments: list[Path]) -> list[Path]:
    """Absolute drive paths in order: each argument a drive (any input `mosmap run` takes) or a `.txt` file
    listing drives; a path named twice is taken once. DataError naming the argument or list file and line."""
    drives = []
    for argument in arguments:
        if argument.suffix == LIST_SUFFIX and argument.is_file():
            drives += _listed(argument)
        elif argument.exists():
            drives.append(_absolute(argument))
        else:
            raise DataError(f"{argument}: no such drive or drive list")
    if not drives:
        raise DataError(f"{', '.join(map(str, arguments))}: no drive listed")
    for path in drives:
        if not path.name:
            raise DataError(f"{path}: not a drive (no folder name to name its outputs after)")
    return list(dict.fromkeys(drives))


def _path_hash(path: Path) -> str:
    return hashlib.sha256(str(path).encode()).hexdigest()[:8]


def name_drives(paths: list[Path]) -> list[DriveJob]:
    """A job for each drive: named after its folder or file, `-<8 hex of the path's SHA-256>` where names repeat."""
    counts = Counter(path.name for path in paths)
    return [
        DriveJob(path.name if counts[path.name] == 1 else f"{path.name}-{_path_hash(path)}", path) for path in paths
    ]


def task_config(config: PipelineConfig, cpus: int) -> PipelineConfig:
    """The config every task runs: weights as an absolute path (workers elsewhere have other working folders),
    the odometry's "all cores" (max_num_threads 0) as the task's `cpus`, and no more scans predicted at once
    than it has `cpus`."""
    weights = config.mos.weights
    odometry_threads = config.odometry.max_num_threads or cpus
    mos = {
        **config.mos.model_dump(),
        "weights": None if weights is None else _absolute(weights),
        "workers": min(config.mos.workers, cpus),
    }
    return config.model_validate(
        {
            **config.model_dump(),
            "mos": mos,
            "odometry": {**config.odometry.model_dump(), "max_num_threads": odometry_threads},
        }
    )


def _file_sha256(path: Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as file:
        for chunk in iter(lambda: file.read(2**20), b""):
            digest.update(chunk)
    return digest.hexdigest()


def run_identity(config: PipelineConfig) -> dict:
    """What besides the drive decides its outputs: the config's SHA-256 and the weights' (done.json keeps both).

    `mos.workers` is left out of the hash: no label, pose or score depends on it, and a task's is capped at its CPUs."""
    from mos.predictor import DEFAULT_WEIGHTS

    weights = config.mos.weights or (DEFAULT_WEIGHTS if DEFAULT_WEIGHTS.is_file() else None)
    return {
        "config_sha256": hashlib.sha256(config.model_dump_json(exclude={"mos": {"workers"}}).encode()).hexdigest(),
        "weights": "untrained (fresh random weights in every task)" if weights is None else _file_sha256(weights),
    }


def earlier_record(folder: Path, job: DriveJob, identity: dict) -> dict | None:
    """done.json of an earlier run of this drive with the same config and weights (skip it), else None (run it).

    DataError where OUT/<name> may not be cleared: it is the drive or holds it, or its done.json names
    another source (another drive's outputs).
    """
    if folder.resolve() == job.source.resolve() or folder.resolve() in job.source.resolve().parents:
        raise DataError(f"{folder}: would clear the drive {job.source} itself; choose another --out")
    try:
        record = json.loads((folder / DONE).read_text())
    except (OSError, ValueError):
        return None
    if not isinstance(record, dict):
        return None
    if record.get("source") != str(job.source):
        raise DataError(
            f"{folder / DONE}: holds the outputs of {record.get('source')}, not {job.source}; "
            "remove that folder or use another --out"
        )
    return record if all(record.get(key) == value for key, value in identity.items()) else None


def _cpu_seconds() -> float:
    usage = resource.getrusage(resource.RUSAGE_SELF)
    return usage.ru_utime + usage.ru_stime


def process_drive(job: DriveJob, attempt: int, out: Path, config: PipelineConfig, identity: dict, cpus: int, board):
    """The Ray task: one drive into OUT/<name>/ with `run_drive`, then done.json; returns its record. A drive
    that an earlier attempt or batch left half-way resumes from its checkpoint where it can, else starts over.

    `board` (a ProgressBoard actor) hears where the task runs and its scans done, after every scan.
    """
    set_thread_count(cpus)  # the task's CPUs
    node, pid = socket.gethostname(), os.getpid()
    board.report.remote(job.name, attempt, node, pid, 0, None)
    folder = out / job.name
    (folder / DONE).unlink(missing_ok=True)  # first: no crash can leave it beside partial outputs
    resume = (folder / CHECKPOINT_FILE).is_file()
    if folder.is_dir() and not resume:
        shutil.rmtree(folder)
    wall, cpu = time.perf_counter(), _cpu_seconds()
    metrics = run_drive(
        job.source,
        folder,
        config,
        overwrite=resume,
        progress=lambda p: board.report.remote(job.name, attempt, node, pid, p.done, p.total),
        resume=None if resume else False,
    )
    record = {
        "drive": job.name,
        "source": str(job.source),
        **identity,
        "scans": metrics["scans"],
        "skipped_scans": len(metrics["skipped"]),
        "hz": metrics["timings"]["total"]["hz"],
        "wall_s": time.perf_counter() - wall,
        "cpu_s": _cpu_seconds() - cpu,
        "peak_memory_mb": metrics["peak_memory_mb"],
        "cpus": cpus,
        "node": node,
        "finished": datetime.now(UTC).isoformat(timespec="seconds"),
    }
    write_json_atomic(folder / DONE, record)
    return record


class ProgressBoard:
    """A Ray actor: every task reports (node, pid, scans done, scans in all) by attempt; the driver reads it all."""

    def __init__(self):
        self.attempts: dict[tuple[str, int], dict] = {}

    def report(self, name: str, attempt: int, node: str, pid: int, done: int, total: int | None) -> None:
        self.attempts[name, attempt] = {"node": node, "pid": pid, "done": done, "total": total}

    def snapshot(self) -> dict[tuple[str, int], dict]:
        return self.attempts


@dataclass
class BatchProgress:
    """What a display shows: drives by state, the running attempts' progress, scans per second overall.

    running: drive name -> {"node", "pid", "done", "total", "attempt"} for tasks that have started;
    queued: tasks submitted that wait for CPUs; scans: scans processed by this batch's tasks (every attempt).
    """

    total: int
    done: int = 0
    skipped: int = 0
    failed: int = 0
    queued: int = 0
    running: dict[str, dict] = field(default_factory=dict)
    scans: int = 0
    elapsed_s: float = 0.0

    @property
    def scans_per_s(self) -> float:
        return self.scans / self.elapsed_s if self.elapsed_s > 0 else 0.0


def _error_line(error: Exception) -> str:
    """One line for batch.json: the task's own exception (DataErrors name their file), or how the worker died."""
    from ray.exceptions import RayTaskError

    cause = error.cause if isinstance(error, RayTaskError) and error.cause is not None else error
    line = (str(cause).strip().splitlines() or [""])[0]
    return line if isinstance(cause, DataError) else f"{type(cause).__name__}: {line}" if line else type(cause).__name__


def _check_reachable(address: str) -> None:
    """ConnectionError at once where a HOST:PORT address takes no connection (ray.init would retry for minutes)."""
    host, _, port = address.rpartition(":")
    if "://" in address or not host or not port.isdigit():
        return
    try:
        socket.create_connection((host, int(port)), timeout=10).close()
    except OSError as error:
        raise ConnectionError(f"{address}: no Ray cluster answers there ({error.strerror or error})") from None


def _init_ray(address: str | None, local_cpus: int | None) -> None:
    import ray

    if address is not None:
        _check_reachable(address)
    try:
        if address is None:
            ray.init(
                address="local",
                num_cpus=local_cpus,
                object_store_memory=LOCAL_OBJECT_STORE_BYTES,
                include_dashboard=False,
                log_to_driver=False,
                logging_level=logging.WARNING,
            )
        else:
            ray.init(address=address, log_to_driver=False, logging_level=logging.WARNING)
    except (ConnectionError, RuntimeError, ValueError) as error:
        where = "a local Ray" if address is None else f"the Ray cluster at {address}"
        raise ConnectionError(f"cannot start or join {where} ({str(error).strip().splitlines()[0]})") from None


def _run_tasks(
    jobs: list[DriveJob],
    rows: dict[str, dict],
    out: Path,
    config: PipelineConfig,
    identity: dict,
    cpus: int,
    retries: int,
    on_update: Callable[[BatchProgress], None] | None,
) -> None:
    """Submit a task a job, resubmit failures up to `retries` times, fill `rows` in as tasks end."""
    import ray
    from ray.exceptions import RayError

    largest = max((node["Resources"].get("CPU", 0) for node in ray.nodes() if node["Alive"]), default=0)
    if cpus > largest:  # such tasks would wait for ever
        raise ValueError(f"{cpus} CPUs a drive: no node of this Ray has more than {largest:g}")
    task = ray.remote(max_calls=1, max_retries=0)(process_drive)
    board = ray.remote(num_cpus=0)(ProgressBoard).remote()
    pending: dict = {}

    def submit(job: DriveJob) -> None:
        rows[job.name]["attempts"] += 1
        options = task.options(num_cpus=cpus, name=f"mosmap drive {job.name}")
        pending[options.remote(job, rows[job.name]["attempts"], out, config, identity, cpus, board)] = job

    for job in jobs:
        submit(job)
    started = time.perf_counter()
    while pending:
        ready, _ = ray.wait(list(pending), num_returns=len(pending), timeout=POLL_S)
        for ref in ready:
            job = pending.pop(ref)
            row = rows[job.name]
            try:
                record = ray.get(ref)
            except RayError as error:
                row["errors"].append(_error_line(error))
                if row["attempts"] <= retries:
                    submit(job)
                else:
                    row.update(status="failed", error=row["errors"][-1])
                continue
            row.update(status="done", **{key: record[key] for key in FIGURES})
        if on_update is not None:
            on_update(_progress(rows, pending, ray.get(board.snapshot.remote()), time.perf_counter() - started))


def _progress(rows: dict, pending: dict, attempts: dict, elapsed_s: float) -> BatchProgress:
    statuses = Counter(row["status"] for row in rows.values())
    progress = BatchProgress(len(rows), statuses["done"], statuses["skipped"], statuses["failed"], elapsed_s=elapsed_s)
    progress.scans = sum(report["done"] for report in attempts.values())
    for job in pending.values():
        attempt = rows[job.name]["attempts"]
        report = attempts.get((job.name, attempt))
        if report is None:
            progress.queued += 1
        else:
            progress.running[job.name] = {**report, "attempt": attempt}
    return progress


def _row(job: DriveJob) -> dict:
    """A drive's row of batch.json before anything ran."""
    figures = dict.fromkeys(FIGURES)
    return {
        "drive": job.name,
        "source": str(job.source),
        "status": "queued",
        "attempts": 0,
        **figures,
        "error": None,
        "errors": [],
    }


def run_batch(
    jobs: list[DriveJob],
    out: Path,
    config: PipelineConfig,
    address: str | None = None,
    local_cpus: int | None = None,
    cpus_per_drive: int = 1,
    retries: int = 1,
    on_update: Callable[[BatchProgress], None] | None = None,
) -> list[dict]:
    """Every job into OUT/<name>/ (complete ones skipped), then OUT/batch.json; returns its rows, in job order.

    address None starts a local Ray on `local_cpus` cores (default: all); otherwise it joins that cluster
    ("auto": the one `ray start` began on this node). `on_update(BatchProgress)` every POLL_S seconds.
    Bad weights raise DataError before any task starts; a Ray that will not start, ConnectionError; more
    CPUs a drive than any node has, ValueError.
    """
    if address is not None and local_cpus is not None:
        raise ValueError("local_cpus is for a local Ray; a cluster's nodes say their own cores")
    out = _absolute(out)
    config = task_config(config, cpus_per_drive)
    load_predictor(config.mos)  # missing or bad weights fail here, once, not in every task
    identity = run_identity(config)
    rows = {job.name: _row(job) for job in jobs}
    todo = []
    for job in jobs:
        try:
            record = earlier_record(out / job.name, job, identity)
        except DataError as error:
            rows[job.name].update(status="failed", error=str(error), errors=[str(error)])
            continue
        if record is None:
            todo.append(job)
        else:
            rows[job.name].update(status="skipped", **{key: record.get(key) for key in FIGURES})
    if on_update is not None:
        on_update(_progress(rows, {}, {}, 0.0))
    started = time.perf_counter()
    if todo:
        import ray

        _init_ray(address, local_cpus)
        try:
            _run_tasks(todo, rows, out, config, identity, cpus_per_drive, retries, on_update)
        finally:
            ray.shutdown()
    document = {
        **identity,
        "address": address or "local",
        "cpus_per_drive": cpus_per_drive,
        "retries": retries,
        "wall_s": time.perf_counter() - started,
        "finished": datetime.now(UTC).isoformat(timespec="seconds"),
        "drives": list(rows.values()),
    }
    out.mkdir(parents=True, exist_ok=True)
    write_json_atomic(out / SUMMARY, document)
    return document["drives"]
