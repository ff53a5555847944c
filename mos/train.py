"""Training of the Scan2Map MOS network (MapMOS's recipe plus sim-to-real augmentation).

Samples come from any `SampleSource` (`len()` and `sample(i)`); mosmap's are replayed drives
(`mapping.training_data`), so this module knows nothing about files or odometry. One step: draw
`batch_size` samples (`short_map_prob` of them with a drive start's map), augment each (sensor-frame noise
and beam dropout, point dropout, a box crop around a random scan point, yaw / roll-pitch / flips /
per-axis scale, a random offset), run the network on the batch, BCE-with-logits over every labelled scan and
map point, Adam. Each epoch ends with validation (moving IoU of scan and map points through
`ScanToMapMOS.predict`, no augmentation) and checkpoints: `last.pt`, `best.pt` (best validation scan IoU)
and `train_state.pt` to resume. With `ema_decay`, validation and `last.pt` / `best.pt` use an exponential
moving average of the weights and BatchNorm statistics: at batch 2 the raw weights swing by several IoU
points from epoch to epoch. Every checkpoint carries the latest validation with `validated_at`, the step
and epoch it was measured at (a last.pt written mid-epoch holds newer weights than that). Order and
augmentation derive from (seed, epoch, step), so a resumed run continues the same sequence.
"""

from __future__ import annotations

import copy
import json
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Protocol

import numpy as np
import torch
from pydantic import BaseModel, ConfigDict, Field

from mos.checkpoint import load_checkpoint, merged_drives, network_from_state_dict, runs_behind, save_checkpoint
from mos.config import MOSConfig
from mos.metrics import IGNORE, MOVING, STATIC_MOVABLE, IoUCounts
from mos.network import MinkUNet14
from mos.predictor import MAP_TIME, SCAN_TIME, ScanToMapMOS, normalized_age, point_logits
from mosmap_common import atomic_path, within_range

LAST, BEST, STATE = "last.pt", "best.pt", "train_state.pt"


@dataclass(frozen=True)
class Sample:
    """One training sample, sensor frame of the scan, metres.

    scan_xyz (N,3) float32, scan_targets (N,) int8 MOVING / STATIC / STATIC_MOVABLE / IGNORE; map_xyz (M,3) float32,
    map_scan (M,) int64 index of the scan each map point came from, map_targets (M,) int8;
    scan_index: the scan's own index (newer than every map point).
    """

    scan_xyz: np.ndarray
    scan_targets: np.ndarray
    map_xyz: np.ndarray
    map_scan: np.ndarray
    map_targets: np.ndarray
    scan_index: int


class SampleSource(Protocol):
    """A drive's samples: `len(source)` of them, `source.sample(i)` the i-th; `source.sample(i, k)` the i-th
    with the map of a drive that started k scans earlier."""

    def __len__(self) -> int: ...

    def sample(self, index: int, history: int | None = None) -> Sample: ...


class AugmentConfig(BaseModel):
    """Training augmentation: MapMOS's geometric set and the sim-to-real additions."""

    model_config = ConfigDict(extra="forbid")

    crop_mean: float = Field(15.0, gt=0, description="half-width (m) of the x/y box crop around a scan point, mean")
    crop_std: float = Field(2.0, ge=0, description="its standard deviation (m)")
    moving_crop_prob: float = Field(
        0.0, ge=0, le=1, description="share of crops centred on a moving scan point (hard examples), not any point"
    )
    tilt_sigma: float = Field(0.2, ge=0, description="roll/pitch standard deviation (rad)")
    tilt_clip: float = Field(0.5, ge=0, description="roll/pitch clip (rad)")
    scale_min: float = Field(0.8, gt=0)
    scale_max: float = Field(1.2, gt=0)
    keep_min: float = Field(0.5, gt=0, le=1, description="point dropout keeps a uniform 50-100 % of points")
    range_noise_max: float = Field(0.03, ge=0, description="range noise sigma (m), drawn uniformly up to this")
    beam_dropout_max: float = Field(0.2, ge=0, le=1, description="share of 0.5-degree elevation rings dropped, up to")
    offset_sigma: float = Field(0.5, ge=0, description="random translation (m), sensor height and voxel phase")
    short_map_prob: float = Field(
        0.2, ge=0, le=1, description="share of samples whose map is a drive's start (the map of the last scans alone)"
    )
    short_map_max: int = Field(5, ge=1, description="such a drive started 1..this many scans before the sample")


class TrainConfig(BaseModel):
    """`mosmap train` settings (MapMOS's recipe by default; batch smaller for CPUs)."""

    model_config = ConfigDict(extra="forbid")

    lr: float = Field(1e-4, gt=0)
    weight_decay: float = Field(1e-4, ge=0)
    lr_gamma: float = Field(0.99, gt=0, le=1, description="StepLR factor per epoch")
    batch_size: int = Field(8, ge=1)
    epochs: int = Field(100, ge=1)
    epoch_samples: int | None = Field(None, ge=1, description="samples an epoch (None: every training sample)")
    max_steps: int | None = Field(None, ge=1)
    max_hours: float | None = Field(None, gt=0, description="stop (after checkpointing) when this much time passed")
    seed: int = 0
    val_samples: int = Field(48, ge=1, description="validation samples, evenly spread over the validation drives")
    checkpoint_minutes: float = Field(5.0, gt=0)
    min_points: int = Field(100, ge=1, description="skip a sample with fewer points after augmentation")
    min_moving_ratio: float = Field(0.001, ge=0, description="skip a batch whose scans are less moving than this")
    ema_decay: float | None = Field(
        None, gt=0, lt=1, description="validate and checkpoint a moving average of the weights, kept per step"
    )
    static_movable_weight: float = Field(
        1.0, ge=0, description="BCE weight of static scan points on movable objects at rest (parked cars)"
    )
    augment: AugmentConfig = AugmentConfig()
    mos: MOSConfig = MOSConfig()


def augment(sample: Sample, rng: np.random.Generator, config: AugmentConfig) -> Sample:
    """A randomly perturbed copy of `sample` (see AugmentConfig); labels follow their points."""
    scan, scan_targets = sample.scan_xyz.astype(np.float64), sample.scan_targets
    map_xyz, map_scan, map_targets = sample.map_xyz.astype(np.float64), sample.map_scan, sample.map_targets

    if config.beam_dropout_max > 0 and len(scan):
        ring = np.floor(np.degrees(np.arctan2(scan[:, 2], np.hypot(scan[:, 0], scan[:, 1]))) / 0.5).astype(np.int64)
        rings = np.unique(ring)
        dropped = rings[rng.random(len(rings)) < rng.uniform(0, config.beam_dropout_max)]
        keep = ~np.isin(ring, dropped)
        scan, scan_targets = scan[keep], scan_targets[keep]
    if config.range_noise_max > 0:
        sigma = rng.uniform(0, config.range_noise_max)
        scan = _range_noise(scan, sigma, rng)
        map_xyz = _range_noise(map_xyz, sigma, rng)

    keep_share = rng.uniform(config.keep_min, 1.0)
    keep = rng.random(len(scan)) < keep_share
    scan, scan_targets = scan[keep], scan_targets[keep]
    keep = rng.random(len(map_xyz)) < keep_share
    map_xyz, map_scan, map_targets = map_xyz[keep], map_scan[keep], map_targets[keep]

    if len(scan):
        moving = np.flatnonzero(scan_targets == MOVING) if config.moving_crop_prob > 0 else []
        on_moving = len(moving) > 0 and rng.random() < config.moving_crop_prob
        center = scan[rng.choice(moving) if on_moving else rng.integers(len(scan)), :2]
        half = max(1.0, rng.normal(config.crop_mean, config.crop_std))
        keep = (np.abs(scan[:, :2] - center) < half).all(1)
        scan, scan_targets = scan[keep], scan_targets[keep]
        keep = (np.abs(map_xyz[:, :2] - center) < half).all(1)
        map_xyz, map_scan, map_targets = map_xyz[keep], map_scan[keep], map_targets[keep]

    roll, pitch = np.clip(rng.normal(0, config.tilt_sigma, 2), -config.tilt_clip, config.tilt_clip)
    rotation = _rotation(rng.uniform(0, 2 * np.pi), roll, pitch)
    flips = np.where(rng.random(3) < 0.5, -1.0, 1.0) * [1, 1, 0] + [0, 0, 1]
    linear = rotation * (flips * rng.uniform(config.scale_min, config.scale_max, 3))[:, None]
    offset = rng.normal(0, config.offset_sigma, 3)
    return replace(
        sample,
        scan_xyz=(scan @ linear.T + offset).astype(np.float32),
        scan_targets=scan_targets,
        map_xyz=(map_xyz @ linear.T + offset).astype(np.float32),
        map_scan=map_scan,
        map_targets=map_targets,
    )


def drive_start(rng: np.random.Generator, config: AugmentConfig) -> int | None:
    """Scans of history for a drive-start sample (1..short_map_max, `short_map_prob` of the draws), else None."""
    return int(rng.integers(1, config.short_map_max + 1)) if rng.random() < config.short_map_prob else None


def range_cropped(sample: Sample, config: MOSConfig) -> Sample:
    """`sample` without the points the predictor's range crop hides from the network."""
    scan = within_range(sample.scan_xyz, config.min_range, config.max_range)
    map_ = within_range(sample.map_xyz, config.min_range, config.max_range)
    return replace(
        sample,
        scan_xyz=sample.scan_xyz[scan],
        scan_targets=sample.scan_targets[scan],
        map_xyz=sample.map_xyz[map_],
        map_scan=sample.map_scan[map_],
        map_targets=sample.map_targets[map_],
    )


def _range_noise(points: np.ndarray, sigma: float, rng: np.random.Generator) -> np.ndarray:
    """Move each (N,3) point along its ray from the origin by N(0, sigma) metres."""
    ranges = np.linalg.norm(points, axis=1, keepdims=True)
    return points * (1 + rng.normal(0, sigma, (len(points), 1)) / np.maximum(ranges, 1e-6))


def _rotation(yaw: float, roll: float, pitch: float) -> np.ndarray:
    """(3,3) R = Rz(yaw) Ry(pitch) Rx(roll)."""
    cy, sy, cp, sp, cr, sr = np.cos(yaw), np.sin(yaw), np.cos(pitch), np.sin(pitch), np.cos(roll), np.sin(roll)
    rz = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]])
    ry = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
    rx = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
    return rz @ ry @ rx


def batch_inputs(samples: Sequence[Sample]) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Network input of a batch, as `ScanToMapMOS.predict` builds it for one sample.

    Returns points (P,4) [x, y, z, t] (t = 0 scan, -1 map), features (P,1) normalised age per sample,
    batch (P,) sample index, targets (P,) int8.
    """
    points, feats, batch, targets = [], [], [], []
    for b, s in enumerate(samples):
        n, m = len(s.scan_xyz), len(s.map_xyz)
        xyz = torch.from_numpy(np.concatenate([s.scan_xyz, s.map_xyz]).astype(np.float32))
        times = torch.full((n + m, 1), MAP_TIME)
        times[:n] = SCAN_TIME
        points.append(torch.cat([xyz, times], 1))
        indices = torch.cat([torch.full((n,), float(s.scan_index)), torch.from_numpy(s.map_scan).to(torch.float32)])
        feats.append(normalized_age(indices).view(-1, 1))
        batch.append(torch.full((n + m,), b, dtype=torch.int64))
        targets.append(torch.from_numpy(np.concatenate([s.scan_targets, s.map_targets]).astype(np.int8)))
    return torch.cat(points), torch.cat(feats), torch.cat(batch), torch.cat(targets)


def evaluate(model: ScanToMapMOS, samples: Sequence[Sample]) -> dict:
    """Moving IoU / precision / recall of scan and map points, each sample predicted as in the pipeline."""
    scan, map_ = IoUCounts(), IoUCounts()
    for s in samples:
        scan_logits, map_logits = model.predict(s.scan_xyz, s.map_xyz, s.map_scan, scan_index=s.scan_index)
        scan.add(scan_logits > 0, s.scan_targets)
        map_.add(map_logits > 0, s.map_targets)
    return {"scan": scan.as_dict(), "map": map_.as_dict(), "samples": len(samples)}


def spread_indices(sources: Sequence[SampleSource], count: int) -> list[tuple[int, int]]:
    """`count` (source, sample) pairs spread evenly over all samples of all sources."""
    pairs = [(k, i) for k, source in enumerate(sources) for i in range(len(source))]
    if len(pairs) <= count:
        return pairs
    return [pairs[int(j)] for j in np.linspace(0, len(pairs) - 1, count).round()]


def train(
    train_sources: Sequence[SampleSource],
    val_sources: Sequence[SampleSource],
    out_dir: str | Path,
    config: TrainConfig | None = None,
    resume: bool = False,
    init_weights: str | Path | None = None,
    provenance: dict | None = None,
    on_step: Callable[[dict], None] | None = None,
) -> dict:
    """Train, validate each epoch, checkpoint into `out_dir`; returns the last epoch's record.

    `resume` continues from out_dir/train_state.pt (weights, optimizer, scheduler, step counters);
    `init_weights` starts from a mosmap checkpoint's weights with a fresh optimizer (and average). `on_step` gets a
    dict after every step (step, epoch, loss of that step or nan when skipped, samples_per_s) and after
    every validation (step, epoch, val), for progress display; on resume first the stored validation's.
    Every checkpoint carries `provenance` (source; train_drives and val_drives, this run's drives as
    `mos.checkpoint.drive_record` names them) with the counters, `train` (the drives of the whole lineage) and,
    from `init_weights`, `started_from` (its name and hash) and `runs` (the flat lineage behind it, see
    mos.checkpoint).
    """
    if resume and init_weights is not None:
        raise ValueError("resume continues train_state.pt's weights: init_weights would be ignored")
    config = config or TrainConfig()
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    torch.manual_seed(config.seed)
    network, started_from = _network(init_weights)
    run = _Run(config, out_dir, network)
    saved = run.resume() if resume else None
    _show_validation(run.state["validation"], on_step)
    run.lineage, run.provenance = _lineage(init_weights, started_from, saved, provenance)
    pairs = [(k, i) for k, source in enumerate(train_sources) for i in range(len(source))]
    if not pairs:
        raise ValueError("no training samples")
    epoch_samples = config.epoch_samples or len(pairs)
    steps_per_epoch = max(1, epoch_samples // config.batch_size)
    val_samples = [val_sources[k].sample(i) for k, i in spread_indices(val_sources, config.val_samples)]
    run.started = run.last_checkpoint = time.monotonic()
    state, record = run.state, {}
    while state["epoch"] < config.epochs and not run.out_of_budget():
        order = np.random.default_rng([config.seed, state["epoch"]]).permutation(len(pairs))[:epoch_samples]
        network.train()
        losses, tick = [], time.monotonic()
        while state["epoch_step"] < steps_per_epoch and not run.out_of_budget():
            step = state["epoch_step"]
            chosen = [pairs[j] for j in order[step * config.batch_size : (step + 1) * config.batch_size]]
            rng = np.random.default_rng([config.seed, state["epoch"], step])
            loss = run.step(_batch(train_sources, chosen, rng, config), len(chosen))
            if loss is not None:
                losses.append(loss)
            _show_step(on_step, state, loss, len(chosen) / max(time.monotonic() - tick, 1e-9))
            tick = time.monotonic()
            if run.checkpoint_due():
                run.save(False)
        if state["epoch_step"] < steps_per_epoch:
            break
        metrics, best = run.end_epoch(val_samples)
        record = run.append_history(metrics, losses, best)
        run.save(best)
        _show_validation(state["validation"], on_step)
    run.save(False)
    return record


class _Run:
    """A training run's network, average, optimiser, schedule and counters, and the checkpoints they go into."""

    def __init__(self, config: TrainConfig, out_dir: Path, network: MinkUNet14) -> None:
        self.config, self.out_dir, self.network = config, out_dir, network
        self.optimizer = torch.optim.Adam(network.parameters(), lr=config.lr, weight_decay=config.weight_decay)
        self.scheduler = torch.optim.lr_scheduler.StepLR(self.optimizer, step_size=1, gamma=config.lr_gamma)
        self.average = copy.deepcopy(network) if config.ema_decay is not None else None
        self.kept = network if self.average is None else self.average  # the weights validated and checkpointed
        self.state = dict(step=0, epoch=0, epoch_step=0, best_iou=-1.0, wall_s=0.0, samples=0, validation=None)
        self.lineage: dict = {}  # train() sets these two from _lineage, and the clocks once the data is loaded
        self.provenance: dict = {}
        self.started = self.last_checkpoint = time.monotonic()

    def resume(self) -> dict:
        """Load weights, average, optimiser, schedule and counters from out_dir/train_state.pt; returns its contents."""
        saved = torch.load(self.out_dir / STATE, map_location="cpu", weights_only=False)
        self.network.load_state_dict(saved["network"])
        if self.average is not None:
            self.average.load_state_dict(saved.get("average") or saved["network"])
        self.optimizer.load_state_dict(saved["optimizer"])
        self.scheduler.load_state_dict(saved["scheduler"])
        self.state = {"validation": None, **saved["counters"]}
        return saved

    def out_of_budget(self) -> bool:
        """Whether `max_steps` steps or `max_hours` hours are done."""
        if self.config.max_steps is not None and self.state["step"] >= self.config.max_steps:
            return True
        return self.config.max_hours is not None and time.monotonic() - self.started >= self.config.max_hours * 3600

    def checkpoint_due(self) -> bool:
        """Whether `checkpoint_minutes` passed since the last checkpoint."""
        return time.monotonic() - self.last_checkpoint > self.config.checkpoint_minutes * 60

    def step(self, batch: list[Sample], drawn: int) -> float | None:
        """Train on `batch` (then update the average) and count the step and its `drawn` samples; loss or None."""
        loss = _train_step(self.network, self.optimizer, batch, self.config)
        if loss is not None and self.average is not None:
            update_average(self.average, self.network, self.config.ema_decay)
        self.state["epoch_step"] += 1
        self.state["step"] += 1
        self.state["samples"] += drawn
        return loss

    def end_epoch(self, val_samples: Sequence[Sample]) -> tuple[dict, bool]:
        """Validate the kept weights, step the schedule and count the epoch; returns (metrics, best scan IoU yet)."""
        metrics = evaluate(ScanToMapMOS(self.config.mos, self.kept), val_samples)
        self.network.train()
        self.scheduler.step()
        self.state["epoch"] += 1
        self.state["epoch_step"] = 0
        iou = metrics["scan"]["iou"]
        best = not math.isnan(iou) and iou > self.state["best_iou"]
        if best:
            self.state["best_iou"] = iou
        self.state["validation"] = {"step": self.state["step"], "epoch": self.state["epoch"], "metrics": metrics}
        return metrics, best

    def append_history(self, metrics: dict, losses: list[float], best: bool) -> dict:
        """The epoch's record (mean loss, learning rate, validation), appended to out_dir/history.jsonl."""
        record = {
            "epoch": self.state["epoch"],
            "step": self.state["step"],
            "train_loss": float(np.mean(losses)) if losses else math.nan,
            "lr": self.scheduler.get_last_lr()[0],
            "validation": metrics,
            "best": best,
        }
        with open(self.out_dir / "history.jsonl", "a") as history:
            history.write(json.dumps(record) + "\n")
        return record

    def save(self, best: bool) -> None:
        """Write last.pt (and best.pt) of the kept weights, then train_state.pt through a temporary file."""
        counters = {**self.state, "wall_s": self.state["wall_s"] + time.monotonic() - self.started}
        info = self.checkpoint_info(counters["wall_s"])
        save_checkpoint(self.out_dir / LAST, self.kept, self.config.mos, info)
        if best:
            save_checkpoint(self.out_dir / BEST, self.kept, self.config.mos, info)
        payload = {
            "network": self.network.state_dict(),
            "average": None if self.average is None else self.average.state_dict(),
            "optimizer": self.optimizer.state_dict(),
            "scheduler": self.scheduler.state_dict(),
            "counters": counters,
            "lineage": self.lineage,
        }
        with atomic_path(self.out_dir / STATE) as tmp:
            torch.save(payload, tmp)
        self.last_checkpoint = time.monotonic()

    def checkpoint_info(self, wall_s: float) -> dict:
        """The provenance last.pt and best.pt carry: the run's, its counters and the latest validation."""
        validation = self.state["validation"] or {}
        return {
            **self.provenance,
            "step": self.state["step"],
            "epoch": self.state["epoch"],
            "wall_s": wall_s,
            "samples_seen": self.state["samples"],
            "train_config": self.config.model_dump(),
            "validation": validation.get("metrics"),
            "validated_at": {k: validation[k] for k in ("step", "epoch")} if validation else None,
        }


def _network(init_weights: str | Path | None) -> tuple[MinkUNet14, dict | None]:
    """A freshly initialised network, or `init_weights`' weights with that checkpoint's provenance."""
    network = MinkUNet14()  # initialised (from the seeded generator) even when replaced
    if init_weights is None:
        return network, None
    state_dict, _, started_from = load_checkpoint(init_weights)
    return network_from_state_dict(state_dict, str(init_weights)), started_from


def _lineage(
    init_weights: str | Path | None, started_from: dict | None, saved: dict | None, provenance: dict | None
) -> tuple[dict, dict]:
    """(lineage, provenance): the weights this run started from, kept in train_state.pt, and what checkpoints record."""
    lineage = {}  # the weights this run started from and the runs behind them: in every checkpoint, kept on --resume
    if init_weights is not None:
        runs = runs_behind(init_weights, started_from)
        lineage = {
            "started_from": {"file": runs[-1]["file"], "sha256": runs[-1]["sha256"]},
            "runs": runs,
            "train": started_from.get("train", []),
        }
    if saved is not None:
        lineage = saved.get("lineage", {})
    provenance = dict(provenance or {})  # train_drives, val_drives: this run's (mosmap train's drive_record)
    provenance["train"] = merged_drives(provenance.get("train_drives", []), lineage.get("train", []))
    if lineage:
        provenance["started_from"] = lineage["started_from"]
        provenance["runs"] = lineage.get("runs", [])  # a train_state.pt from before the flat lineage has none
    return lineage, provenance


def _batch(
    sources: Sequence[SampleSource], chosen: list[tuple[int, int]], rng: np.random.Generator, config: TrainConfig
) -> list[Sample]:
    """The (source, sample) pairs `chosen`, drawn and augmented with `rng`, less those left with too few points."""
    batch = []
    for k, i in chosen:
        sample = sources[k].sample(i, drive_start(rng, config.augment))
        batch.append(augment(range_cropped(sample, config.mos), rng, config.augment))
    return [s for s in batch if len(s.scan_xyz) and len(s.scan_xyz) + len(s.map_xyz) >= config.min_points]


@torch.no_grad()
def update_average(average: MinkUNet14, network: MinkUNet14, decay: float) -> None:
    """average <- decay * average + (1 - decay) * network, over weights and BatchNorm statistics (in place)."""
    for mean, current in zip(average.state_dict().values(), network.state_dict().values(), strict=True):
        if mean.is_floating_point():
            mean.lerp_(current, 1 - decay)
        else:
            mean.copy_(current)


def _show_validation(validation: dict | None, on_step: Callable[[dict], None] | None) -> None:
    """Hand a validation ({"step", "epoch", "metrics"}) to `on_step` as its (step, epoch, val) update."""
    if validation is not None and on_step is not None:
        on_step({"step": validation["step"], "epoch": validation["epoch"], "val": validation["metrics"]})


def _show_step(on_step: Callable[[dict], None] | None, state: dict, loss: float | None, samples_per_s: float) -> None:
    """Hand a step's (step, epoch, loss or nan when skipped, samples_per_s) update to `on_step`."""
    if on_step is not None:
        loss = math.nan if loss is None else loss
        on_step({"step": state["step"], "epoch": state["epoch"], "loss": loss, "samples_per_s": samples_per_s})


def _train_step(
    network: MinkUNet14, optimizer: torch.optim.Optimizer, batch: list[Sample], config: TrainConfig
) -> float | None:
    """One optimiser step on `batch`; None (no step) when the skip rules reject it."""
    if not batch:
        return None
    scan_targets = np.concatenate([s.scan_targets for s in batch])
    if (scan_targets == MOVING).sum() < config.min_moving_ratio * max(1, (scan_targets != IGNORE).sum()):
        return None
    points, feats, batch_index, targets = batch_inputs(batch)
    logits = point_logits(network, points, feats, config.mos.voxel_size, batch_index)
    labelled = targets != IGNORE
    weights = torch.where(targets[labelled] == STATIC_MOVABLE, config.static_movable_weight, 1.0)
    loss = torch.nn.functional.binary_cross_entropy_with_logits(
        logits[labelled], (targets[labelled] == MOVING).float(), weight=weights
    )
    optimizer.zero_grad(set_to_none=True)
    loss.backward()
    optimizer.step()
    return loss.item()
