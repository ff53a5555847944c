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

from mos.checkpoint import lineage_entry, load_checkpoint, merged_drives, network_from_state_dict, save_checkpoint
from mos.config import MOSConfig
from mos.metrics import IGNORE, MOVING, STATIC_MOVABLE, IoUCounts
from mos.network import MinkUNet14
from mos.predictor import MAP_TIME, SCAN_TIME, ScanToMapMOS, normalized_age, point_logits
from mosmap_common import within_range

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
    """
    if resume and init_weights is not None:
        raise ValueError("resume continues train_state.pt's weights: init_weights would be ignored")
    config = config or TrainConfig()
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    torch.manual_seed(config.seed)
    network = MinkUNet14()
    lineage = {}  # the weights this run started from: recorded in every checkpoint, kept across --resume
    if init_weights is not None:
        state_dict, _, started_from = load_checkpoint(init_weights)
        network = network_from_state_dict(state_dict, str(init_weights))
        lineage = {"started_from": lineage_entry(init_weights, started_from), "train": started_from.get("train", [])}
    optimizer = torch.optim.Adam(network.parameters(), lr=config.lr, weight_decay=config.weight_decay)
    scheduler = torch.optim.lr_scheduler.StepLR(optimizer, step_size=1, gamma=config.lr_gamma)
    average = copy.deepcopy(network) if config.ema_decay is not None else None
    kept = network if average is None else average  # the weights validated and checkpointed
    state = {"step": 0, "epoch": 0, "epoch_step": 0, "best_iou": -1.0, "wall_s": 0.0, "samples": 0, "validation": None}
    if resume:
        saved = torch.load(out_dir / STATE, map_location="cpu", weights_only=False)
        network.load_state_dict(saved["network"])
        if average is not None:
            average.load_state_dict(saved.get("average") or saved["network"])
        optimizer.load_state_dict(saved["optimizer"])
        scheduler.load_state_dict(saved["scheduler"])
        state = {"validation": None, **saved["counters"]}
        lineage = saved.get("lineage", {})
        _show_validation(state["validation"], on_step)

    provenance = dict(provenance or {})
    if lineage:
        provenance["started_from"] = lineage["started_from"]
        provenance["train"] = merged_drives(provenance.get("train", []), lineage["train"])
    pairs = [(k, i) for k, source in enumerate(train_sources) for i in range(len(source))]
    if not pairs:
        raise ValueError("no training samples")
    epoch_samples = config.epoch_samples or len(pairs)
    steps_per_epoch = max(1, epoch_samples // config.batch_size)
    val_samples = [val_sources[k].sample(i) for k, i in spread_indices(val_sources, config.val_samples)]
    started, last_checkpoint = time.monotonic(), time.monotonic()
    wall_before = state["wall_s"]
    record: dict = {}

    def save(best: bool) -> None:
        counters = {**state, "wall_s": wall_before + time.monotonic() - started}
        validation = state["validation"] or {}
        info = {
            **provenance,
            "step": state["step"],
            "epoch": state["epoch"],
            "wall_s": counters["wall_s"],
            "samples_seen": state["samples"],
            "train_config": config.model_dump(),
            "validation": validation.get("metrics"),
            "validated_at": {k: validation[k] for k in ("step", "epoch")} if validation else None,
        }
        save_checkpoint(out_dir / LAST, kept, config.mos, info)
        if best:
            save_checkpoint(out_dir / BEST, kept, config.mos, info)
        payload = {
            "network": network.state_dict(),
            "average": None if average is None else average.state_dict(),
            "optimizer": optimizer.state_dict(),
            "scheduler": scheduler.state_dict(),
            "counters": counters,
            "lineage": lineage,
        }
        tmp = out_dir / (STATE + ".tmp")
        torch.save(payload, tmp)
        tmp.replace(out_dir / STATE)

    def out_of_budget() -> bool:
        if config.max_steps is not None and state["step"] >= config.max_steps:
            return True
        return config.max_hours is not None and time.monotonic() - started >= config.max_hours * 3600

    while state["epoch"] < config.epochs and not out_of_budget():
        order = np.random.default_rng([config.seed, state["epoch"]]).permutation(len(pairs))[:epoch_samples]
        network.train()
        losses, tick = [], time.monotonic()
        while state["epoch_step"] < steps_per_epoch and not out_of_budget():
            step = state["epoch_step"]
            chosen = order[step * config.batch_size : (step + 1) * config.batch_size]
            rng = np.random.default_rng([config.seed, state["epoch"], step])
            batch = []
            for j in chosen:
                sample = train_sources[pairs[j][0]].sample(pairs[j][1], drive_start(rng, config.augment))
                batch.append(augment(range_cropped(sample, config.mos), rng, config.augment))
            batch = [s for s in batch if len(s.scan_xyz) and len(s.scan_xyz) + len(s.map_xyz) >= config.min_points]
            loss = _train_step(network, optimizer, batch, config)
            if loss is not None and average is not None:
                update_average(average, network, config.ema_decay)
            state["epoch_step"] += 1
            state["step"] += 1
            state["samples"] += len(chosen)
            if loss is not None:
                losses.append(loss)
            if on_step is not None:
                elapsed = time.monotonic() - tick
                on_step(
                    {
                        "step": state["step"],
                        "epoch": state["epoch"],
                        "loss": math.nan if loss is None else loss,
                        "samples_per_s": len(chosen) / max(elapsed, 1e-9),
                    }
                )
            tick = time.monotonic()
            if time.monotonic() - last_checkpoint > config.checkpoint_minutes * 60:
                save(False)
                last_checkpoint = time.monotonic()
        if state["epoch_step"] < steps_per_epoch:
            break
        metrics = evaluate(ScanToMapMOS(config.mos, kept), val_samples)
        network.train()
        scheduler.step()
        state["epoch"] += 1
        state["epoch_step"] = 0
        iou = metrics["scan"]["iou"]
        best = not math.isnan(iou) and iou > state["best_iou"]
        if best:
            state["best_iou"] = iou
        state["validation"] = {"step": state["step"], "epoch": state["epoch"], "metrics": metrics}
        record = {
            "epoch": state["epoch"],
            "step": state["step"],
            "train_loss": float(np.mean(losses)) if losses else math.nan,
            "lr": scheduler.get_last_lr()[0],
            "validation": metrics,
            "best": best,
        }
        with open(out_dir / "history.jsonl", "a") as history:
            history.write(json.dumps(record) + "\n")
        save(best)
        last_checkpoint = time.monotonic()
        _show_validation(state["validation"], on_step)
    save(False)
    return record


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
