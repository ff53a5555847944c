"""mosmap's MOS checkpoint format and the conversion of MapMOS (PyTorch Lightning) checkpoints.

A checkpoint is `torch.save({"format": "mosmap-mos/1", "state_dict": ..., "config": ..., "provenance": ...})`:
the MinkUNet14 state dict, the stored MOSConfig fields and a provenance dict (where the weights came from).
MapMOS checkpoints hold `state_dict` with keys `mos.MinkUNet.<module>...` in
MinkowskiEngine's layout; mosmap's network uses the same module names and kernel-slot order, so
conversion renames keys and reshapes the 1x1 conv bias.

Provenance names no path of the machine that wrote it: a checkpoint is named by its file name and SHA-256
(`checkpoint_ref`), a drive by what regenerates it (`drive_record`). The lineage is one flat list, `runs`:
every checkpoint behind these weights, parents before children, each with what its own provenance said of
its run (`run_record`); `started_from` / `averaged_from` name the parents in it. `train` holds the training
drives of the whole lineage, `train_drives` those of this run alone. tools/provenance.py turns this into
mos/weights/default.json and converts the nested, path-naming records of older checkpoints.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import pickle
import re
import types
import zipfile
from collections.abc import Sequence
from datetime import UTC, datetime
from pathlib import Path

import torch

from mos.config import MOSConfig
from mos.network import MinkUNet14
from mosmap_common import DataError, atomic_path

FORMAT = "mosmap-mos/1"
MAPMOS_PREFIX = "mos.MinkUNet."


class CheckpointError(DataError):
    """A file that is not a readable checkpoint of the expected kind."""


def save_checkpoint(path: str | Path, network: MinkUNet14, config: MOSConfig, provenance: dict) -> Path:
    """Write `network`'s weights with `config` and `provenance` to `path` atomically."""
    path = Path(path)
    payload = {
        "format": FORMAT,
        "state_dict": {k: v.detach().cpu() for k, v in network.state_dict().items()},
        "config": config.stored(),
        "provenance": dict(provenance),
    }
    with atomic_path(path) as tmp:
        torch.save(payload, tmp)
    return path


def load_checkpoint(path: str | Path) -> tuple[dict, MOSConfig, dict]:
    """Read a mosmap checkpoint: (state_dict, config, provenance); CheckpointError if it is not one."""
    payload = _torch_load(path)
    if not isinstance(payload, dict) or payload.get("format") != FORMAT:
        found = payload.get("format") if isinstance(payload, dict) else type(payload).__name__
        hint = " (a MapMOS checkpoint? convert it with `mosmap convert-mapmos`)" if _is_mapmos(payload) else ""
        raise CheckpointError(f"{path}: not a {FORMAT} checkpoint (format: {found!r}){hint}")
    try:
        config = MOSConfig(**payload["config"])
    except Exception as exc:
        raise CheckpointError(f"{path}: invalid config in checkpoint: {exc}") from exc
    return payload["state_dict"], config, payload.get("provenance") or {}


def network_from_state_dict(state_dict: dict, source: str) -> MinkUNet14:
    """A MinkUNet14 with these weights; CheckpointError naming `source` on missing/extra/misshaped keys."""
    network = MinkUNet14()
    expected = network.state_dict()
    missing = sorted(set(expected) - set(state_dict))
    unexpected = sorted(set(state_dict) - set(expected))
    misshaped = [
        f"{k} {tuple(state_dict[k].shape)} != {tuple(v.shape)}"
        for k, v in expected.items()
        if k in state_dict and tuple(state_dict[k].shape) != tuple(v.shape)
    ]
    if missing or unexpected or misshaped:
        raise CheckpointError(
            f"{source}: weights do not fit MapMOS's MinkUNet14: missing {missing[:5]}, "
            f"unexpected {unexpected[:5]}, misshaped {misshaped[:5]}"
        )
    network.load_state_dict(state_dict)
    return network


# What a run record keeps of a checkpoint's provenance: its own run, not the lineage's union of drives.
RUN_KEYS = (
    "source",
    "started_from",
    "averaged_from",
    "step",
    "epoch",
    "samples_seen",
    "wall_s",
    "train_drives",
    "val_drives",
    "train_config",
)
# Real scans (not simulated) are named relative to this folder, as tools/parity.py finds them.
DATA = Path(os.environ.get("MOSMAP_DATA", Path(__file__).resolve().parents[1].parent / "shared" / "data"))


def checkpoint_ref(path: str | Path, **extra) -> dict:
    """How provenance names the checkpoint at `path`: its file name and SHA-256 (never its folder), and `extra`."""
    path = Path(path)
    return {"file": path.name, "sha256": hashlib.sha256(path.read_bytes()).hexdigest(), **extra}


def run_record(path: str | Path, provenance: dict) -> dict:
    """The checkpoint at `path` as one run of a lineage: its name and hash, and what `provenance` (its own)
    says of its run (source, parents, counters, its own drives and recipe)."""
    return {**checkpoint_ref(path), **{k: provenance[k] for k in RUN_KEYS if k in provenance}}


def runs_behind(path: str | Path, provenance: dict) -> list[dict]:
    """Every run behind the checkpoint at `path` (whose provenance is `provenance`), parents first, itself last."""
    return merged_runs(provenance.get("runs", []), [run_record(path, provenance)])


def merged_runs(*lists: Sequence[dict]) -> list[dict]:
    """The runs of several lineages: each checkpoint (file name and hash) once, first seen first."""
    merged = {}
    for run in (run for runs in lists for run in runs):
        merged.setdefault((run["file"], run.get("sha256")), run)
    return list(merged.values())


def drive_record(folder: str | Path) -> dict:
    """How provenance names the drive in sequence folder `folder`, without the machine's paths.

    A simulated drive (its agents.json): the sensor, seed, scans and layout that `mosmap simulate` regenerates it
    from, and `simulator`: the version its agents.json records (`mapping.simulation.drive.simulator_version`), or
    for drives simulated before it did, the name of the data folder `tools/make_training_drives.py DATA` wrote it
    into (DATA/{train,val}/<sensor>-s<seed>-n<scans>/sequences/00; null for a drive simulated elsewhere).
    Any other drive: {"name": its folder relative to the real-scan folder (MOSMAP_DATA),
    or its last folders outside it}.
    """
    folder = Path(folder).resolve()
    if (folder / "agents.json").is_file():
        document = json.loads((folder / "agents.json").read_text())
        sensor, seed, scans = document["sensor"]["name"], document["seed"], document["scans"]
        up = [parent.name for parent in folder.parents]  # root's sequences/, root, its set, DATA, ...
        made = len(up) > 3 and up[1] == f"{sensor}-s{seed}-n{scans}" and up[2] in ("train", "val")
        return {
            "sensor": sensor,
            "seed": seed,
            "scans": scans,
            "layout": document.get("layout"),
            "simulator": document.get("simulator") or (up[3] if made else None),
        }
    if folder.is_relative_to(DATA.resolve()):
        return {"name": folder.relative_to(DATA.resolve()).as_posix()}
    return {"name": "/".join(folder.parts[-3 if folder.parent.name == "sequences" else -1 :])}


def merged_drives(*lists: Sequence[dict | str]) -> list[dict | str]:
    """The training drives behind weights derived from several lineages: each drive once, first seen first."""
    merged = {}
    for drive in (drive for drives in lists for drive in drives or ()):
        merged.setdefault(json.dumps(drive, sort_keys=True), drive)
    return list(merged.values())


def average_checkpoints(parts: Sequence[tuple[str | Path, float]], target: str | Path) -> Path:
    """Write the weighted average of mosmap checkpoints (path, share) to `target`; shares are normalised.

    Every float tensor is averaged, weights and BatchNorm running statistics alike (the batch counters take
    the largest). For checkpoints of one lineage, e.g. snapshots of one training run (stochastic weight
    averaging) or a fine-tune and the weights it started from (weight-space ensembling): both smooth the
    noise of small-batch training. All parts must share one MOSConfig; the provenance lists the parts (name,
    hash, share) and the runs behind them.
    """
    if not parts:
        raise ValueError("nothing to average")
    for path, share in parts:
        if not (math.isfinite(share) and share > 0):
            raise ValueError(f"{path}: share {share} is not a positive number")
    if any(Path(path).resolve() == Path(target).resolve() for path, _ in parts):
        raise ValueError(f"{target}: the output is one of the checkpoints averaged")
    if Path(target).is_dir():
        raise ValueError(f"{target}: is a folder, not a checkpoint file to write")
    total = sum(share for _, share in parts)
    average, config, sources, train, runs = {}, None, [], [], []
    for path, share in parts:
        state_dict, part_config, provenance = load_checkpoint(path)
        network_from_state_dict(state_dict, str(path))  # shapes and keys checked before averaging
        if config is not None and part_config != config:
            raise CheckpointError(f"{path}: MOS config {part_config!r} differs from the first part's {config!r}")
        config = part_config
        for key, value in state_dict.items():
            if value.is_floating_point():
                average[key] = average.get(key, 0) + value.double() * (share / total)
            else:
                average[key] = torch.maximum(average[key], value) if key in average else value.clone()
        part_runs = runs_behind(path, provenance)
        sources.append({"file": part_runs[-1]["file"], "sha256": part_runs[-1]["sha256"], "share": share / total})
        runs = merged_runs(runs, part_runs)
        train = merged_drives(train, provenance.get("train", []))
    network = network_from_state_dict(
        {k: v.to(torch.float32) if v.is_floating_point() else v for k, v in average.items()}, "average"
    )
    provenance = {"source": "average of mosmap checkpoints", "averaged_from": sources, "runs": runs, "train": train}
    return save_checkpoint(target, network, config, provenance)


def mapmos_to_mosmap_state_dict(mapmos_state_dict: dict) -> dict:
    """Rename a MapMOS Lightning state dict (`mos.MinkUNet.*`, MinkowskiEngine modules) to MinkUNet14's.

    block1.0.conv1.kernel -> block1.conv1.weight (one BasicBlock per stage), bn0.bn.weight ->
    bn0.weight (MinkowskiBatchNorm wraps a BatchNorm1d), final.bias (1, C) -> (C,). Kernels keep their
    (K, Cin, Cout) layout: mosmap orders kernel slots as MinkowskiEngine does (x fastest).
    """
    converted = {}
    for key, value in mapmos_state_dict.items():
        if not key.startswith(MAPMOS_PREFIX):
            raise CheckpointError(f"unexpected key {key!r}: MapMOS network keys start with {MAPMOS_PREFIX!r}")
        name = key[len(MAPMOS_PREFIX) :]
        name = re.sub(r"^(block\d)\.0\.", r"\1.", name)
        name = name.replace(".bn.", ".")
        name = re.sub(r"\.kernel$", ".weight", name)
        if name == "final.bias":
            value = value.reshape(-1)
        converted[name] = value
    return converted


def convert_mapmos_checkpoint(source: str | Path, target: str | Path, config: MOSConfig | None = None) -> Path:
    """Convert a MapMOS checkpoint file to a mosmap checkpoint.

    `config` is stored with the weights; the default is MapMOS's (voxel 0.1 m, 50 m crop). MapMOS's KITTI
    configs use no crop: pass `MOSConfig(max_range=None)` (`mosmap convert-mapmos --no-crop`) for those weights.
    """
    payload = _torch_load(source)
    if not _is_mapmos(payload):
        raise CheckpointError(
            f"{source}: not a MapMOS checkpoint (expected a dict with 'state_dict' keys starting {MAPMOS_PREFIX!r})"
        )
    state_dict = mapmos_to_mosmap_state_dict(payload["state_dict"])
    network = network_from_state_dict(state_dict, str(source))
    provenance = {
        "source": "MapMOS checkpoint converted by mosmap convert-mapmos",
        "file": Path(source).name,
        "sha256": hashlib.sha256(Path(source).read_bytes()).hexdigest(),
        "converted_at": datetime.now(UTC).isoformat(timespec="seconds"),
    }
    return save_checkpoint(target, network, config or MOSConfig(), provenance)


def _is_mapmos(payload) -> bool:
    state = payload.get("state_dict") if isinstance(payload, dict) else None
    return isinstance(state, dict) and any(str(k).startswith(MAPMOS_PREFIX) for k in state)


def _torch_load(path: str | Path):
    """torch.load on CPU; Lightning's pickled hyper-parameters (classes we lack) become placeholders."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"{path}: no such file")
    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError:
        pass  # pickled non-tensor objects, e.g. MapMOS's config classes: retry without executing them
    except Exception as exc:
        raise _unreadable(path, exc) from exc
    try:
        return torch.load(path, map_location="cpu", weights_only=False, pickle_module=_placeholder_pickle)
    except Exception as exc:
        raise _unreadable(path, exc) from exc


def _unreadable(path: Path, exc: Exception) -> CheckpointError:
    """Why torch could not read `path`, in one line: empty, truncated, damaged, or another kind of file."""
    try:
        with path.open("rb") as file:
            head = file.read(8)
    except OSError as error:
        return CheckpointError(f"{path}: cannot read: {error.strerror}")
    if not head:
        reason = "the file is empty"
    elif head.startswith(b"PK"):
        reason = (
            f"a zip archive but not a torch checkpoint ({_first_line(exc)})"
            if zipfile.is_zipfile(path)
            else "a damaged or truncated zip archive (an interrupted copy or download?)"
        )
    elif head[0] != 0x80:
        reason = f"neither a zip archive nor a pickle (it starts with {head!r})"
    else:
        reason = f"a pickle torch cannot read ({_first_line(exc)})"
    return CheckpointError(f"{path}: not a torch checkpoint: {reason}")


def _first_line(exc: Exception) -> str:
    return str(exc).splitlines()[0] if str(exc) else type(exc).__name__


class _Placeholder:
    """Stands in for any pickled class outside the allow-list; keeps its arguments and state inert."""

    def __init__(self, *args, **kwargs):
        self.args = args

    def __setstate__(self, state):
        self.state = state


class _PlaceholderUnpickler(pickle.Unpickler):
    """Resolves only torch's tensor/storage rebuilders and plain containers; nothing else is imported."""

    ALLOWED = {
        ("collections", "OrderedDict"),
        ("torch._utils", "_rebuild_tensor_v2"),
        ("torch._utils", "_rebuild_parameter"),
        ("torch", "Size"),
    }

    def find_class(self, module, name):
        if (module, name) in self.ALLOWED or (module == "torch" and name.endswith("Storage")):
            return super().find_class(module, name)
        return type(name, (_Placeholder,), {"__module__": "placeholder." + module})


_placeholder_pickle = types.ModuleType("mos_placeholder_pickle", "the pickle_module of the lenient torch.load")
_placeholder_pickle.Unpickler = _PlaceholderUnpickler
_placeholder_pickle.load = lambda file, **kwargs: _PlaceholderUnpickler(file, **kwargs).load()
