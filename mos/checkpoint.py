"""mosmap's MOS checkpoint format and the conversion of MapMOS (PyTorch Lightning) checkpoints.

A checkpoint is `torch.save({"format": "mosmap-mos/1", "state_dict": ..., "config": ..., "provenance": ...})`:
the MinkUNet14 state dict, the stored MOSConfig fields and a free-form provenance dict (where the
weights came from). MapMOS checkpoints hold `state_dict` with keys `mos.MinkUNet.<module>...` in
MinkowskiEngine's layout; mosmap's network uses the same module names and kernel-slot order, so
conversion renames keys and reshapes the 1x1 conv bias.
"""

from __future__ import annotations

import hashlib
import math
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


LINEAGE_KEYS = ("source", "step", "samples_seen", "wall_s", "averaged_from", "started_from")


def lineage_entry(path: str | Path, provenance: dict, **extra) -> dict:
    """What a checkpoint derived from the one at `path` records of it: the file, `extra` (e.g. its share), its
    source, counters and its own lineage (parts averaged, weights a run started from)."""
    return {"file": str(path), **extra, **{k: provenance[k] for k in LINEAGE_KEYS if k in provenance}}


def merged_drives(*lists: Sequence[str]) -> list[str]:
    """The training drives behind weights derived from several lineages: each drive once, first seen first."""
    return list(dict.fromkeys(drive for drives in lists for drive in drives or ()))


def average_checkpoints(parts: Sequence[tuple[str | Path, float]], target: str | Path) -> Path:
    """Write the weighted average of mosmap checkpoints (path, share) to `target`; shares are normalised.

    Every float tensor is averaged, weights and BatchNorm running statistics alike (the batch counters take
    the largest). For checkpoints of one lineage, e.g. snapshots of one training run (stochastic weight
    averaging) or a fine-tune and the weights it started from (weight-space ensembling): both smooth the
    noise of small-batch training. All parts must share one MOSConfig; the provenance lists the parts.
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
    average, config, sources, train = {}, None, [], []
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
        sources.append(lineage_entry(path, provenance, share=share / total))
        train = merged_drives(train, provenance.get("train", []))
    network = network_from_state_dict(
        {k: v.to(torch.float32) if v.is_floating_point() else v for k, v in average.items()}, "average"
    )
    provenance = {"source": "average of mosmap checkpoints", "averaged_from": sources, "train": train}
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
