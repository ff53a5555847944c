"""The static-map pipeline (MapMOS): registration, Scan2Map MOS, volumetric belief, masked TSDF, exports.

Per scan i (Mersch et al., RA-L 2023, Sec. III and IV-D; MapMOS's pipeline.py):
  1. register the scan with KISS-ICP (or take the drive's ground-truth pose);
  2. predict moving logits for the scan and for the local map as it was before scan i, both in scan i's
     sensor frame (as in training);
  3. fuse into the belief every scan point the network saw and the map points it called moving;
  4. add scan i to the local map, prune the local map and the belief around the sensor;
  5. once `delay` scans wait, query the belief for the oldest (fused with the `delay - 1` scans after
     it) and integrate into the TSDF its points whose belief voxel is static AND whose own scan
     prediction is static; at the end the waiting scans are flushed the same way.
A raw TSDF takes every point; with baselines a 4DMOS-style TSDF takes the points its receding-horizon
fusion calls static (`mapping.baseline`). The world frame is the first scan's sensor frame, metres.
Scan i+1's prediction needs scan i in the local map but not its logits, so up to `mos.workers` predictions
run at once in threads (and the 4DMOS-style steps in one of their own) while steps 3 and 5 take their
results in scan order: the outputs do not depend on the overlap.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import resource
import shutil
import signal
import threading
import time
import warnings
from collections import deque
from collections.abc import Callable, Iterator
from concurrent.futures import Executor, Future, ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import numpy as np
import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError

from belief import VolumetricBelief
from belief.voxel_hash import VoxelHash
from mapping.baseline import RecedingHorizonMOS
from mapping.checkpoint import FILE as CHECKPOINT_FILE
from mapping.checkpoint import check_resumable, read_checkpoint, read_header, settings_of, write_checkpoint
from mapping.datasets import open_drive
from mapping.evaluation import add_scan
from mapping.io.dynamicmap import pcd_header
from mapping.io.mesh_io import save_mesh
from mapping.io.ply import write_ply_chunks
from mapping.io.point_stream import PointStream
from mapping.io.poses import write_kitti_poses, write_tum_poses
from mapping.io.semantic_kitti import MOVING_LABEL, STATIC_LABEL, moving_targets, write_labels, write_scan
from mapping.local_map import LocalMap
from mapping.odometry import Odometry, OdometryConfig, transform
from mapping.spill import TileSpill, group_by_tile, unique_tiles
from mapping.tsdf import TSDFVolume
from mapping.tsdf.tiles import merge_tiles, mesh_tiles
from mos.metrics import MOVING, STATIC, IoUCounts
from mosmap_common import (
    DataError,
    numba_is_threadsafe,
    release_free_memory,
    resident_mb,
    set_thread_count,
    within_range,
    write_json_atomic,
    write_text_atomic,
)

# A merged mesh of more triangles is left as tiles alone (about 1,000 scans of an HDL-64E drive at the defaults):
# ~250 MB of PLY and about 1 GB of memory to build it beside the tiles.
MERGE_MAX_FACES = 10_000_000
PRESETS = Path(__file__).parent / "presets"  # NAME.yaml: settings for a kind of sensor, `--config NAME`
TILES = ".tiles"  # OUT/.tiles/STORE/: the tiles the sensor has left (mapping.spill)
DYNAMICMAP_OUTPUT = "mosmap_output.pcd"  # every static point, the DynamicMap benchmark's `<method>_output.pcd`
OUTPUT_FILES = (
    "meshes",
    "labels",
    "static_scans",
    "static_map.ply",
    "poses_kitti.txt",
    "poses_tum.txt",
    "metrics.json",
    "report.md",
    "report.html",
    DYNAMICMAP_OUTPUT,
    PointStream(DYNAMICMAP_OUTPUT).body.name,
    "figures",
    "config.yaml",
    TILES,
    CHECKPOINT_FILE,
)
# Every this many scans the stores write out the tiles the sensor has left (mapping.spill).
SPILL_EVERY = 20
# Stores updated from scans leaving the delay buffer (or the 4DMOS-style one), behind the newest scan.
DELAYED_STORES = ("tsdf_belief", "tsdf_4dmos", "static_map", "removed")


class DataConfig(BaseModel):
    """Which scans of the drive: `first` skips that many (`--jump`), `n_scans` caps the count (`-n`)."""

    model_config = ConfigDict(extra="forbid")

    dataloader: str | None = Field(None, description="kiss-icp dataloader name; None: SemanticKITTI folder")
    sequence: str | None = Field(None, description="sequence of a SemanticKITTI root or multi-sequence dataloader")
    topic: str | None = Field(None, description="a bag's point-cloud topic; None: its only one")
    first: int = Field(0, ge=0)
    n_scans: int | None = Field(None, ge=1)
    scan_period: float = Field(0.1, gt=0, description="seconds a scan: poses_tum.txt's times where the drive has none")
    gt_poses: bool | None = Field(
        None,
        description="use the drive's poses instead of KISS-ICP; None: where the drive prefers its own (DynamicMap)",
    )


class MOSSection(BaseModel):
    """The network: voxel size and range crop come from the checkpoint; `delay` is MapMOS's delay_mos."""

    model_config = ConfigDict(extra="forbid")

    weights: Path | None = Field(None, description="mosmap checkpoint; None: the shipped mos/weights/default.pt")
    allow_untrained: bool = False
    device: str = "cpu"
    threads: int | None = Field(
        1,
        ge=1,
        description="torch threads on CPU (None: torch's default); 1 is robust where other jobs share the cores",
    )
    workers: int = Field(
        2,
        ge=1,
        le=16,
        description="scans predicted at once (threads, each on `threads` torch threads); labels do not depend on it",
    )
    delay: int = Field(10, ge=1, description="scans fused before a scan's belief is queried (10-slot buffer)")


class BeliefSection(BaseModel):
    model_config = ConfigDict(extra="forbid")

    voxel_size: float = Field(0.25, gt=0)
    max_range: float = Field(150.0, gt=0, description="voxels farther from the sensor are dropped (metres)")


class TSDFSection(BaseModel):
    """VDBFusion's KITTI settings."""

    model_config = ConfigDict(extra="forbid")

    voxel_size: float = Field(0.1, gt=0)
    sdf_trunc: float = Field(0.3, gt=0)
    space_carving: bool = False
    min_weight: float = Field(5.0, ge=0, description="marching cubes skips voxels with less weight")
    threads: int | None = Field(1, ge=1)


class OutputsSection(BaseModel):
    model_config = ConfigDict(extra="forbid")

    mesh_format: Literal["ply", "obj", "glb"] = "ply"
    baselines: bool = Field(False, description="also build the 4DMOS-style TSDF (runs the network twice a scan)")
    save_static_scans: bool = False
    static_map_voxel: float = Field(0.1, gt=0, description="voxel of static_map.ply's downsampling (metres)")
    report: bool = True
    tile_size: float = Field(
        51.2,
        gt=0,
        le=100_000,
        allow_inf_nan=False,
        description="side of the square tiles of the meshes and of what is kept on disk (metres, whole TSDF blocks)",
    )
    merge_meshes: bool = Field(
        True, description=f"also write meshes/NAME.* merged from the tiles while under {MERGE_MAX_FACES:,} triangles"
    )
    checkpoint_every: int | None = Field(
        300, ge=1, description="scans between the checkpoints `mosmap run --resume` continues from (None: none)"
    )


class PipelineConfig(BaseModel):
    """Everything `mosmap run` does, one YAML (`--config`); written to OUT/config.yaml."""

    model_config = ConfigDict(extra="forbid")

    data: DataConfig = DataConfig()
    odometry: OdometryConfig = OdometryConfig()
    mos: MOSSection = MOSSection()
    belief: BeliefSection = BeliefSection()
    tsdf: TSDFSection = TSDFSection()
    outputs: OutputsSection = OutputsSection()

    @classmethod
    def from_yaml(cls, path: str | os.PathLike) -> PipelineConfig:
        """Read a config YAML; a DataError naming the file when it does not parse or validate."""
        try:
            return cls(**(yaml.safe_load(Path(path).read_text()) or {}))
        except ValidationError as error:
            raise DataError(f"{path}: not a valid pipeline config ({validation_message(error)})") from None
        except (OSError, yaml.YAMLError, ValueError) as error:
            problem = str(error).splitlines()[0]
            raise DataError(f"{path}: not a valid pipeline config ({problem})") from None

    @classmethod
    def load(cls, name: str | os.PathLike) -> PipelineConfig:
        """A config YAML file, or a preset by name (`presets()`); DataError when it is neither."""
        if Path(name).is_file():
            return cls.from_yaml(name)
        preset = PRESETS / f"{name}.yaml"
        if preset.is_file():
            return cls.from_yaml(preset)
        raise DataError(f"{name}: neither a config file nor a preset ({', '.join(presets())})")

    def with_overrides(self, overrides: dict[str, object]) -> PipelineConfig:
        """A validated copy with the dotted fields (`{"data.n_scans": 10}`) replaced. ValueError for a name that
        is no setting, ValidationError for a bad value."""
        data = self.model_dump()
        for key, value in overrides.items():
            section, _, name = key.partition(".")
            if section not in data:
                raise ValueError(f"{key}: no such setting (sections: {', '.join(data)})")
            if name not in data[section]:
                raise ValueError(f"{key}: no such setting ({section} has {', '.join(data[section])})")
            data[section][name] = value
        return type(self).model_validate(data)

    def to_yaml(self) -> str:
        return yaml.safe_dump(json.loads(self.model_dump_json()), sort_keys=False)


def presets() -> list[str]:
    """Names of the shipped presets (mapping/presets/NAME.yaml)."""
    return sorted(path.stem for path in PRESETS.glob("*.yaml"))


def validation_message(error: ValidationError) -> str:
    """A pydantic error on one line: `field.path: problem` for each problem."""
    return "; ".join(f"{'.'.join(map(str, e['loc']))}: {e['msg']}" for e in error.errors())


def load_predictor(section: MOSSection):
    """The ScanToMapMOS to run: `weights`, else the shipped default; untrained only when allowed.

    Sets the calling thread's torch and numba threads to `section.threads` (`set_thread_count`)."""
    import torch

    from mos.predictor import DEFAULT_WEIGHTS, ScanToMapMOS

    set_thread_count(section.threads)
    if section.device != "cpu" and section.device.startswith("cuda") and not torch.cuda.is_available():
        raise DataError(f"--device {section.device}: this torch build has no CUDA device")

    if section.weights is not None:
        return ScanToMapMOS.from_checkpoint(section.weights, device=section.device)
    if DEFAULT_WEIGHTS.is_file():
        return ScanToMapMOS.from_checkpoint(DEFAULT_WEIGHTS, device=section.device)
    if not section.allow_untrained:
        raise DataError(
            f"{DEFAULT_WEIGHTS}: no shipped MOS weights; pass --weights FILE, or --allow-untrained for a test run"
        )
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return ScanToMapMOS()


@dataclass
class ScanRecord:
    """One scan on its way through the pipeline: `register` fills it, `fuse` takes the network's results and
    drops what only the network needed (`release_inputs`), the delay buffer holds it until `_finish`.

    rows (K,) index the input points the odometry kept; points (K,3) sensor frame and world (K,3) world frame,
    metres; outside (D,3) world frame: the finite input points the odometry's range crop dropped (labelled
    static, never seen by the network); pose (4,4) world <- sensor; targets (K,) or None; labels (n_input,)
    ground truth of every input point, or None; map_world / map_sensor (M,3): the local map before this scan;
    prediction and baseline_step: futures of (result, seconds); scan_logits (K,) once fused.
    """

    index: int
    name: str
    n_input: int
    rows: np.ndarray
    pose: np.ndarray
    points: np.ndarray | None
    world: np.ndarray
    outside: np.ndarray
    targets: np.ndarray | None
    labels: np.ndarray | None
    map_world: np.ndarray | None
    map_sensor: np.ndarray | None
    prediction: Future | None = None
    baseline_step: Future | None = None
    scan_logits: np.ndarray | None = None

    @property
    def position(self) -> np.ndarray:
        """(3,) sensor position in the world frame, metres."""
        return self.pose[:3, 3]

    def release_inputs(self) -> None:
        """Drop the network's inputs and the futures: a buffered record holds arrays only (and pickles)."""
        self.points = self.map_world = self.map_sensor = self.prediction = self.baseline_step = None


class InlineExecutor(Executor):
    """Runs each submitted call at once in the calling thread: the pipeline's steps one at a time, where numba
    cannot run parallel kernels from several threads (its workqueue layer)."""

    def submit(self, function, /, *args, **kwargs) -> Future:
        future = Future()
        try:
            future.set_result(function(*args, **kwargs))
        except Exception as error:
            future.set_exception(error)
        return future


@contextlib.contextmanager
def interrupt_between_scans() -> Iterator[Callable[[], bool]]:
    """Ctrl-C (SIGINT) sets a flag, read through the yielded function, that the scan loop checks between scans,
    so a run stops where its state is whole and can write a checkpoint; a second Ctrl-C interrupts at once.
    Outside the main thread (where signal handlers cannot be set) nothing changes."""
    if threading.current_thread() is not threading.main_thread():
        yield lambda: False
        return
    hits = []

    def handler(signum, frame):
        if hits:
            raise KeyboardInterrupt
        hits.append(signum)

    previous = signal.signal(signal.SIGINT, handler)
    try:
        yield lambda: bool(hits)
    finally:
        signal.signal(signal.SIGINT, previous)


def _timed(function: Callable, *args):
    """(function(*args), seconds it took): a worker thread's share of a stage."""
    start = time.perf_counter()
    return function(*args), time.perf_counter() - start


def scan_labels(n_input: int, rows: np.ndarray, moving: np.ndarray) -> np.ndarray:
    """(n_input,) uint32 labels of an input scan: MOVING_LABEL where the kept `rows` are `moving`, else STATIC_LABEL."""
    labels = np.full(n_input, STATIC_LABEL, np.uint32)
    labels[rows[moving]] = MOVING_LABEL
    return labels


@dataclass(frozen=True)
class RunProgress:
    """What a run reports after each scan: scans done of `total`, scans a second since it (re)started, resident
    memory (MB) and tiles on disk."""

    done: int
    total: int
    hz: float
    memory_mb: float
    tiles_on_disk: int


@dataclass
class RunState:
    """What a run accumulates besides the volumes: timings, scores, skipped scans."""

    seconds: dict[str, float] = field(default_factory=dict)
    scores: dict[str, IoUCounts] = field(default_factory=dict)
    map_counts: dict[str, dict[str, int]] = field(default_factory=dict)
    skipped: list[dict] = field(default_factory=list)
    processed: int = 0
    moving_share: list[tuple[int, float]] = field(default_factory=list)  # (scan index, share of its points masked)

    def timed(self, stage: str, start: float) -> float:
        now = time.perf_counter()
        self.add_seconds(stage, now - start)
        return now

    def add_seconds(self, stage: str, seconds: float) -> None:
        self.seconds[stage] = self.seconds.get(stage, 0.0) + seconds

    def score(self, row: str, predicted: np.ndarray, truth: np.ndarray | None) -> None:
        """Count a scan's predicted labels against its ground-truth labels, every input point, as `mosmap eval`."""
        if truth is not None:
            add_scan(self.scores.setdefault(row, IoUCounts()), predicted, truth)

    def count_map(self, name: str, kept: np.ndarray, targets: np.ndarray | None) -> None:
        """Static-map scores: how many static points a map kept and how many moving points it removed."""
        if targets is None:
            return
        counts = self.map_counts.setdefault(name, {"static": 0, "static_kept": 0, "moving": 0, "moving_removed": 0})
        static, moving = targets == STATIC, targets == MOVING
        counts["static"] += int(static.sum())
        counts["static_kept"] += int((static & kept).sum())
        counts["moving"] += int(moving.sum())
        counts["moving_removed"] += int((moving & ~kept).sum())


class VoxelPoints:
    """Voxel-downsampled points (the mean point of each voxel); memory follows the mapped extent."""

    def __init__(self, voxel_size: float):
        self.voxel_size = voxel_size
        self._hash = VoxelHash(voxel_size, {"sum": ((3,), np.float64), "count": ((), np.int64)})

    def add(self, points: np.ndarray) -> None:
        if len(points) == 0:
            return
        rows = self._hash.find_or_insert(self._hash.keys(points))
        np.add.at(self._hash.columns["sum"], rows, points)
        np.add.at(self._hash.columns["count"], rows, 1)

    def points(self) -> np.ndarray:
        rows = self._hash.live_rows()
        return self._hash.columns["sum"][rows] / self._hash.columns["count"][rows, None]

    def _tiles(self, side: float) -> tuple[np.ndarray, np.ndarray]:
        """Live rows and the (R, 2) tile of each voxel centre."""
        rows = self._hash.live_rows()
        return rows, np.floor(self._hash.voxel_centers(rows)[:, :2] / side).astype(np.int64)

    def resident_tiles(self, side: float) -> np.ndarray:
        """(T, 2) tiles of `side` metres holding voxels: mapping.spill's store interface."""
        return unique_tiles(self._tiles(side)[1])

    def pop_tiles(self, side: float, tiles: set[tuple[int, int]]) -> dict[tuple[int, int], dict[str, np.ndarray]]:
        """Remove these tiles' voxels; returns each tile's keys, point sums and counts."""
        rows, tile = self._tiles(side)
        groups = {t: rows[r] for t, r in group_by_tile(tile, tiles).items()}
        columns = self._hash.columns
        out = {
            t: {"keys": self._hash.row_keys[r], "sum": columns["sum"][r], "count": columns["count"][r]}
            for t, r in groups.items()
        }
        if groups:
            self._hash.remove(np.concatenate(list(groups.values())))
        return out

    def put(self, arrays: dict[str, np.ndarray]) -> None:
        """Take back voxels `pop_tiles` gave (none of them present)."""
        rows = self._hash.find_or_insert(arrays["keys"])
        self._hash.columns["sum"][rows] += arrays["sum"]
        self._hash.columns["count"][rows] += arrays["count"]

    @staticmethod
    def points_of(arrays: dict[str, np.ndarray]) -> np.ndarray:
        """The mean points of one tile as `pop_tiles` gives it."""
        return arrays["sum"] / arrays["count"][:, None]


class StaticMapPipeline:
    """`mosmap run` on one drive: `StaticMapPipeline(drive, out, config).run()` writes OUT and returns metrics.

    `predictor` (default: `load_predictor(config.mos)`) needs `.config` (a MOSConfig) and
    `.predict(scan_points, map_points, map_timestamps, scan_index)` as `mos.ScanToMapMOS` has them.
    `resume()` before `run()` continues from OUT's checkpoint instead of the drive's first scan.
    """

    # What a checkpoint holds (mapping.checkpoint): every attribute that changes from scan to scan.
    CHECKPOINTED = (
        "odometry", "local_map", "belief", "volumes", "static_map", "removed", "truth",
        "waiting", "state", "poses", "times", "spills", "static_points",
    )  # fmt: skip

    def __init__(self, drive, out_dir: str | os.PathLike, config: PipelineConfig | None = None, predictor=None):
        self.drive = drive
        self.out = Path(out_dir)
        self.config = config or PipelineConfig()
        self.predictor = predictor if predictor is not None else load_predictor(self.config.mos)
        c = self.config
        self.odometry = Odometry(c.odometry)
        self.local_map = LocalMap.from_config(c.odometry)
        self.belief = VolumetricBelief(c.belief.voxel_size, c.belief.max_range)
        self.volumes = {
            name: self._volume() for name in ("belief", "raw", *(("4dmos",) if c.outputs.baselines else ()))
        }
        self.baseline = RecedingHorizonMOS(self.predictor) if c.outputs.baselines else None
        self.static_map = VoxelPoints(c.outputs.static_map_voxel)
        self.waiting: deque[ScanRecord] = deque()
        self.state = RunState()
        self.poses: list[np.ndarray] = []
        self.times: list[float] = []
        self.removed = VoxelPoints(0.2)
        self.truth = {"moving": VoxelPoints(0.1), "static": VoxelPoints(0.1)}
        self.tile_blocks = max(1, round(c.outputs.tile_size / (8 * c.tsdf.voxel_size)))
        stores = {f"tsdf_{name}": volume for name, volume in self.volumes.items()}
        stores.update(
            static_map=self.static_map, removed=self.removed, **{f"truth_{k}": v for k, v in self.truth.items()}
        )
        # A store is updated with points within max_range of a sensor position; its cells (a TSDF block, a voxel
        # whose centre picks the tile) reach a cell beyond them.
        side = self.tile_blocks * 8 * c.tsdf.voxel_size
        cell = {
            name: 8 * c.tsdf.voxel_size if name.startswith("tsdf") else store.voxel_size
            for name, store in stores.items()
        }
        keep = c.outputs.checkpoint_every is not None
        self.spills = {
            name: TileSpill(
                store, self.out / TILES / name, side, c.odometry.max_range + c.tsdf.sdf_trunc + cell[name], keep
            )
            for name, store in stores.items()
        }
        self.checkpoint = self.out / CHECKPOINT_FILE
        self.static_points = PointStream(self.out / DYNAMICMAP_OUTPUT)
        self.done = 0  # scans of scan_indices() taken so far: where a resumed run starts
        self.earlier_seconds = 0.0  # wall time of the runs before a resume
        self.resumed_from: int | None = None  # scans done at the checkpoint this run resumed from
        self._first_scan: str | None = None  # SHA-256 of the first scan's points (`_identity`)

    def _volume(self) -> TSDFVolume:
        t = self.config.tsdf
        return TSDFVolume(t.voxel_size, t.sdf_trunc, t.space_carving, threads=t.threads)

    def scan_indices(self) -> range:
        data = self.config.data
        stop = len(self.drive) if data.n_scans is None else min(len(self.drive), data.first + data.n_scans)
        return range(min(data.first, len(self.drive)), stop)

    def run(self, progress: Callable[[RunProgress], None] | None = None) -> dict:
        """Process the drive, write every output; `progress(RunProgress)` after each scan. Once every output is
        written the checkpoint and the tiles on disk go; a run that fails keeps them for `resume()`."""
        try:
            metrics = self._run(progress)
        except BaseException:
            if not self.checkpoint.exists():
                shutil.rmtree(self.out / TILES, ignore_errors=True)  # nothing could resume from them
            raise
        shutil.rmtree(self.out / TILES, ignore_errors=True)
        self.checkpoint.unlink(missing_ok=True)
        return metrics

    def _run(self, progress: Callable[[RunProgress], None] | None) -> dict:
        indices, c = self.scan_indices(), self.config
        if len(indices) == 0:
            raise DataError(
                f"{self.drive.name}: no scans to process (the drive has {len(self.drive)}; check -n/--jump)"
            )
        given = c.data.gt_poses if c.data.gt_poses is not None else getattr(self.drive, "prefers_given_poses", False)
        gt = self._ground_truth_poses() if given else None
        started, processed_before = time.perf_counter(), self.state.processed
        in_flight: deque[ScanRecord] = deque()
        overlap = c.mos.workers > 1 or self.baseline is not None
        in_threads = not overlap or numba_is_threadsafe()

        def pool(workers: int) -> Executor:
            if not in_threads:
                return InlineExecutor()
            return ThreadPoolExecutor(workers, initializer=set_thread_count, initargs=(c.mos.threads,))

        with pool(c.mos.workers) as mos, pool(1) as baseline, interrupt_between_scans() as interrupted:
            for index in indices[self.done :]:
                registered = self.register(index, None if gt is None else gt[index], mos, baseline)
                self.done += 1
                if registered is not None:
                    in_flight.append(registered)
                every, stop = c.outputs.checkpoint_every, interrupted()
                checkpoint = every is not None and (self.done % every == 0 or stop) and self.done < len(indices)
                while in_flight and (len(in_flight) >= c.mos.workers or self.done == len(indices) or checkpoint):
                    self.fuse(in_flight.popleft())
                if checkpoint:
                    self._write_checkpoint(len(indices), self.earlier_seconds + time.perf_counter() - started)
                if stop:
                    raise KeyboardInterrupt
                if progress is not None:
                    hz = (self.state.processed - processed_before) / (time.perf_counter() - started)
                    on_disk = sum(len(spill.on_disk) for spill in self.spills.values())
                    progress(RunProgress(self.done, len(indices), hz, resident_mb(), on_disk))
        if self.state.processed == 0:
            first = self.state.skipped[0]["error"] if self.state.skipped else ""
            raise DataError(f"no readable scan in the {len(indices)} scans of {self.drive.name} (first: {first})")
        while self.waiting:
            self._finish(self.waiting.popleft())
        if self.baseline is not None:
            for finished in self.baseline.flush():
                self._finish_baseline(*finished)
        self.state.seconds["total"] = self.earlier_seconds + time.perf_counter() - started
        return self._write_outputs()

    def _write_checkpoint(self, total: int, elapsed_s: float) -> None:
        """Every changing attribute (CHECKPOINTED, and the 4DMOS-style buffer) to OUT/.checkpoint.pkl; then the
        tiles the previous checkpoint needed and this one does not are deleted. Booked under "checkpoint"."""
        t = time.perf_counter()
        state = {name: getattr(self, name) for name in self.CHECKPOINTED}
        state["baseline"] = None if self.baseline is None else self.baseline.buffer
        header = {"done": self.done, "scans": total, "elapsed_s": elapsed_s, **self._identity()}
        write_checkpoint(self.checkpoint, header, state)
        for spill in self.spills.values():
            spill.commit()
        self.state.timed("checkpoint", t)

    def _identity(self) -> dict:
        """The drive (name, scans and a SHA-256 of its first scan's points) and the settings a checkpoint must match
        to be resumed."""
        if self._first_scan is None:
            points = self.drive.read(self.scan_indices()[0])[0] if len(self.scan_indices()) else np.zeros((0, 3))
            self._first_scan = hashlib.sha256(np.ascontiguousarray(points, np.float64).tobytes()).hexdigest()
        drive = {"name": self.drive.name, "scans": len(self.drive), "first_scan": self._first_scan}
        return {"drive": drive, "settings": settings_of(self.config)}

    def resume(self) -> dict:
        """Take the state of OUT's checkpoint; DataError naming it when it is missing, damaged, of another drive
        or other settings, or a tile file it lists is gone (nothing in OUT is changed then). Returns its header."""
        if not self.checkpoint.is_file():
            if (self.out / "metrics.json").is_file():
                raise DataError(f"{self.out}: holds a finished run, nothing to resume; --overwrite starts again")
            if any((self.out / name).exists() for name in OUTPUT_FILES):
                raise DataError(
                    f"{self.out}: holds a run interrupted before its first checkpoint (outputs.checkpoint_every), "
                    "nothing to resume; --overwrite starts again"
                )
        header, state = read_checkpoint(self.checkpoint)
        identity = self._identity()
        check_resumable(self.checkpoint, header, identity["drive"], identity["settings"])
        for name, spill in state["spills"].items():
            spill.folder = self.out / TILES / name
            spill.check_files(self.checkpoint)
        state["static_points"].path = self.out / DYNAMICMAP_OUTPUT
        state["static_points"].rewind()  # checks before it cuts; then nothing below can fail
        for spill in state["spills"].values():
            spill.drop_unlisted()
        for name in self.CHECKPOINTED:
            setattr(self, name, state[name])
        if self.baseline is not None:
            self.baseline.buffer = state["baseline"]
        self.done, self.earlier_seconds = header["done"], header["elapsed_s"]
        self.resumed_from = self.done
        return header

    def _ground_truth_poses(self) -> np.ndarray:
        poses = self.drive.poses
        if poses is None:
            raise DataError(f"{self.drive.name}: --gt-poses needs ground-truth poses, and the drive has none")
        return np.linalg.inv(poses[self.scan_indices()[0]]) @ poses

    def register(self, index: int, gt_pose: np.ndarray | None, mos: Executor, baseline: Executor):
        """Steps 1, 2 and 4 of the module docstring for scan `index`: read, register, hand the network the
        scan and the local map as it was before it (`mos`, and the 4DMOS-style step to `baseline`), add the
        scan to the local map. Returns the ScanRecord for `fuse`, or None for a bad scan (recorded)."""
        state, t = self.state, time.perf_counter()
        name = self.drive.scan_name(index)
        try:
            points, timestamps = self.drive.read(index)
            finite = np.flatnonzero(np.isfinite(points).all(axis=1))
            if len(finite) == 0:
                raise DataError(f"{name}: no finite point ({len(points)} points)")
            if timestamps is not None:
                timestamps = timestamps[finite]
            labels = self.drive.labels(index) if self.drive.has_labels else None
            t = state.timed("read", t)
            result = self.odometry.register(points[finite], timestamps, pose=gt_pose)
        except (DataError, ValueError, OSError) as error:
            state.skipped.append({"index": index, "scan": name, "error": str(error)})
            return None
        t = state.timed("odometry", t)
        rows = finite[result.kept]
        targets = None if labels is None else moving_targets(labels)[rows]
        map_world, map_stamps = self.local_map.points_and_timestamps()
        map_sensor = transform(map_world, np.linalg.inv(result.pose))
        outside = transform(points[np.setdiff1d(finite, rows, assume_unique=True)], result.pose)
        scan = ScanRecord(
            index, name, len(points), rows, result.pose, result.points, result.world_points(), outside, targets,
            labels, map_world, map_sensor,
        )  # fmt: skip
        scan.prediction = mos.submit(_timed, self.predictor.predict, result.points, map_sensor, map_stamps, index)
        if self.baseline is not None:
            args = (index, result.points, result.map_points, result.pose, scan)
            scan.baseline_step = baseline.submit(_timed, self.baseline.step, *args)
        self.local_map.add(result.map_points, index)
        self.local_map.prune(result.position)
        state.timed("local map", t)
        return scan

    def fuse(self, scan: ScanRecord) -> None:
        """Steps 3 and 5 for a registered scan, in scan order: its logits into the belief, its points into the
        raw TSDF, the 4DMOS-style scans that leave their buffer, the delay buffer."""
        state, world = self.state, scan.world
        (scan.scan_logits, map_logits), seconds = scan.prediction.result()
        state.add_seconds("mos", seconds)
        t = time.perf_counter()
        self._visit(scan.position, "truth_moving", "truth_static", "tsdf_raw")
        if scan.targets is not None:
            self.truth["moving"].add(world[scan.targets == MOVING])
            self.truth["static"].add(world[scan.targets == STATIC])
        mos = self.predictor.config
        seen = within_range(scan.points, mos.min_range, mos.max_range)
        fused_map = (map_logits > 0) & within_range(scan.map_sensor, 0.0, self.config.belief.max_range)
        self.belief.update(
            np.concatenate([world[seen], scan.map_world[fused_map]]),
            np.concatenate([scan.scan_logits[seen], map_logits[fused_map]]),
        )
        moving_now = self.belief.query(world) > 0
        state.score("belief without delay", scan_labels(scan.n_input, scan.rows, moving_now), scan.labels)
        self.belief.prune(scan.position)
        t = state.timed("belief", t)

        self.volumes["raw"].integrate(world, scan.position)
        state.count_map("raw", np.ones(len(world), bool), scan.targets)
        state.timed("tsdf", t)
        if scan.baseline_step is not None:
            finished, seconds = scan.baseline_step.result()
            state.add_seconds("baseline", seconds)
            for leaving in finished:
                self._finish_baseline(*leaving)

        self.poses.append(scan.pose)
        stamp = self.drive.scan_time(scan.index)
        self.times.append(scan.index * self.config.data.scan_period if stamp is None else stamp)
        state.processed += 1
        if state.processed % SPILL_EVERY == 0:
            t = time.perf_counter()
            delayed = self.waiting[0].position if self.waiting else scan.position
            for name, spill in self.spills.items():  # the stores fed from the delay buffer, from where it is
                spill.leave(delayed if name in DELAYED_STORES else scan.position)
            release_free_memory()
            state.timed("write", t)
        scan.release_inputs()
        self.waiting.append(scan)
        if len(self.waiting) == self.config.mos.delay:
            self._finish(self.waiting.popleft())

    def _finish(self, scan: ScanRecord) -> None:
        """Query the belief for a scan leaving the delay buffer, write its labels, integrate its static points."""
        t = time.perf_counter()
        belief_moving = self.belief.query(scan.world) > 0
        scan_moving = scan.scan_logits > 0
        static = ~belief_moving & ~scan_moving
        predicted = {
            folder: scan_labels(scan.n_input, scan.rows, moving)
            for folder, moving in (("belief", belief_moving), ("scan", scan_moving), ("map", ~static))
        }
        self.state.score("scan", predicted["scan"], scan.labels)
        self.state.score("belief with delay", predicted["belief"], scan.labels)
        self.state.count_map("belief", static, scan.targets)
        self.state.moving_share.append((scan.index, float(1.0 - static.mean()) if len(static) else 0.0))
        t = self.state.timed("belief", t)
        self._visit(scan.position, "tsdf_belief", "static_map", "removed")
        self.volumes["belief"].integrate(scan.world[static], scan.position)
        self.static_map.add(scan.world[static])
        self.static_points.append(self._drive_frame(np.concatenate([scan.world[static], scan.outside])))
        self.removed.add(scan.world[~static])
        t = self.state.timed("tsdf", t)
        for folder, labels in predicted.items():
            self._write_labels(folder, scan.name, labels)
        if self.config.outputs.save_static_scans:
            kept = scan.rows[static]
            sensor = transform(scan.world[static], np.linalg.inv(scan.pose))
            write_scan(self.out / "static_scans" / f"{scan.name}.bin", np.column_stack([sensor, np.zeros(len(kept))]))
        self.state.timed("write", t)

    def _finish_baseline(self, world: np.ndarray, pose: np.ndarray, moving: np.ndarray, scan: ScanRecord) -> None:
        """A scan leaving the 4DMOS-style buffer: its labels and its static points into that TSDF."""
        predicted = scan_labels(scan.n_input, scan.rows, moving)
        self.state.score("4DMOS-style", predicted, scan.labels)
        self.state.count_map("4dmos", ~moving, scan.targets)
        self._visit(scan.position, "tsdf_4dmos")
        self.volumes["4dmos"].integrate(world[~moving], scan.position)
        self._write_labels("4dmos", scan.name, predicted)

    def _drive_frame(self, world: np.ndarray) -> np.ndarray:
        """World points in the frame of the drive's own poses where the run takes them (a DynamicMap folder's
        world, which its benchmark scores in); else as they are (the first scan's sensor frame)."""
        poses = self.drive.poses
        if not getattr(self.drive, "prefers_given_poses", False) or poses is None:
            return world
        return transform(world, poses[self.scan_indices()[0]])

    def _visit(self, position: np.ndarray, *stores: str) -> None:
        """Read back the tiles of these stores near `position` (3,) before they are updated from there."""
        for name in stores:
            self.spills[name].visit(position)

    def _write_labels(self, folder: str, name: str, labels: np.ndarray) -> None:
        """labels/FOLDER/NAME.label: one label a point of the input scan (`scan_labels`)."""
        write_labels(self.out / "labels" / folder / f"{name}.label", labels)

    def _write_outputs(self) -> dict:
        """Everything but the labels (written scan by scan): first what needs no meshing (static map tile by
        tile, poses, config, metrics), so that a failure while meshing loses none of it; then each volume's mesh
        tile by tile (meshes/tiles/NAME/IX_IY.ply, meshes/tiles/index.json), merged into meshes/NAME.* while it
        fits, and the metrics again with the mesh scores, and the report."""
        from mapping.report import metrics_document, write_report

        out, c, t = self.out, self.config, time.perf_counter()
        tiles, read = self.spills["static_map"].everything()
        write_ply_chunks(out / "static_map.ply", (VoxelPoints.points_of(read(tile)) for tile in tiles))
        self.static_points.finish(pcd_header(self.static_points.count))
        poses = np.array(self.poses)
        write_kitti_poses(out / "poses_kitti.txt", poses)
        write_tum_poses(out / "poses_tum.txt", poses, np.array(self.times))
        write_text_atomic(out / "config.yaml", c.to_yaml())
        self._write_metrics(metrics_document(self, {}, self._peak_mb()))
        meshes = self._write_meshes()
        if meshes:  # the mesh scores and the report's figure take whole point sets, as small as a merged mesh
            for name in ("removed", "truth_moving", "truth_static"):
                self.spills[name].recall_all()
        self.state.timed("write", t)
        metrics = metrics_document(self, meshes, self._peak_mb())
        self._write_metrics(metrics)
        if c.outputs.report:
            write_report(out, metrics, meshes, self.removed.points())
        return metrics

    def _write_meshes(self) -> dict:
        """Each volume's tiles and tile index; returns the merged meshes (those not merged, by
        `outputs.merge_meshes` or MERGE_MAX_FACES, are left out: they are scored and drawn nowhere)."""
        out, c, tile_blocks = self.out, self.config, self.tile_blocks
        index, meshes = {"tile_size_m": tile_blocks * 8 * c.tsdf.voxel_size, "meshes": {}}, {}
        for name in self.volumes:
            tiles, entries, faces, merged = [], [], 0, c.outputs.merge_meshes
            stored, read = self.spills[f"tsdf_{name}"].everything()

            def blocks_of(tile, read=read):
                arrays = read(tile)
                return None if arrays is None else (arrays["coords"], arrays["tsdf"], arrays["weights"])

            for tile in mesh_tiles(stored, blocks_of, c.tsdf.voxel_size, c.tsdf.min_weight, tile_blocks):
                if len(tile.mesh.faces) == 0:
                    continue
                path = save_mesh(tile.mesh, out / "meshes" / "tiles" / name / f"{tile.name}.ply")
                bounds = tile.mesh.bounds.tolist()  # the tile's square, and up to a voxel beyond where cubes end
                entries.append({"tile": list(tile.index), "file": str(path.relative_to(out / "meshes" / "tiles"))})
                entries[-1].update(bounds=bounds, triangles=len(tile.mesh.faces))
                faces += len(tile.mesh.faces)
                merged = merged and faces <= MERGE_MAX_FACES
                if merged:
                    tiles.append(tile.mesh)
                else:
                    tiles.clear()  # a mesh too large to merge keeps no tile in memory
            index["meshes"][name] = {"merged": merged, "triangles": faces, "tiles": entries}
            if merged:
                meshes[name] = merge_tiles(tiles)
                save_mesh(meshes[name], out / "meshes" / f"{name}.{c.outputs.mesh_format}")
        write_json_atomic(out / "meshes" / "tiles" / "index.json", index)
        return meshes

    def _write_metrics(self, metrics: dict) -> None:
        write_json_atomic(self.out / "metrics.json", metrics)

    @staticmethod
    def _peak_mb() -> float:
        return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def prepare_output(out: str | os.PathLike, config: PipelineConfig, overwrite: bool = False) -> Path:
    """Create OUT; an earlier run's outputs are removed only with `overwrite`; a folder of scans is refused."""
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise DataError(f"{out}: exists and is not a folder")
    if (out / "velodyne").is_dir() or (out / "sequences").is_dir():
        raise DataError(f"{out}: holds scans (velodyne/ or sequences/); write the run's outputs to another folder")
    earlier = [name for name in OUTPUT_FILES if (out / name).exists()]
    if CHECKPOINT_FILE in earlier and not overwrite:
        header = read_header(out / CHECKPOINT_FILE)
        raise FileExistsError(
            f"{out}: holds a run interrupted after {header['done']} of {header['scans']} scans; pass --resume to "
            "continue it, or --overwrite to start again"
        )
    if earlier and not overwrite:
        raise FileExistsError(f"{out}: holds an earlier run ({', '.join(earlier)}); pass --overwrite to replace it")
    for name in earlier:
        path = out / name
        shutil.rmtree(path) if path.is_dir() else path.unlink()
    out.mkdir(parents=True, exist_ok=True)
    return out


def run_drive(
    data: str | os.PathLike,
    out: str | os.PathLike,
    config: PipelineConfig,
    overwrite: bool = False,
    progress: Callable[[RunProgress], None] | None = None,
    resume: bool | None = False,
) -> dict:
    """`mosmap run`'s work for one drive, also what each `mosmap batch` task runs: open the drive at `data`,
    write every output to `out`, return the metrics. `progress(RunProgress)` after each scan (None: no display).
    `resume` continues from OUT's checkpoint; None: where it can, else start again as `overwrite` allows. Bad
    input raises DataError, an earlier run in `out` FileExistsError (unless `overwrite`)."""
    if resume and overwrite:
        raise ValueError("--resume continues the run in OUT and --overwrite replaces it: pass one")
    drive = open_drive(data, config.data.dataloader, config.data.sequence, config.data.topic, config.data.scan_period)
    pipeline = StaticMapPipeline(drive, out, config)
    try:
        if resume is not False:
            pipeline.resume()
        else:
            prepare_output(out, config, overwrite)
    except DataError:
        if resume is not None:
            raise
        prepare_output(out, config, overwrite)
    return pipeline.run(progress)
