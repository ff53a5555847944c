"""Checkpoint round trip, clear errors for wrong files, MapMOS conversion and its CLI command."""

import itertools
import re
import sys
import types

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from mapping.cli import app
from mos import MOSConfig, ScanToMapMOS
from mos.checkpoint import (
    FORMAT,
    CheckpointError,
    convert_mapmos_checkpoint,
    load_checkpoint,
    mapmos_to_mosmap_state_dict,
    save_checkpoint,
)
from mos.network import MinkUNet14
from mos.sparse import BatchNorm


def mapmos_layout(network: MinkUNet14) -> dict:
    """The state dict MapMOS's Lightning module would hold for these weights (MinkowskiEngine names)."""
    out = {}
    for module_name, module in network.named_modules():
        me_module = "mos.MinkUNet." + re.sub(r"^(block\d)\.", r"\1.0.", module_name)
        for key, value in itertools.chain(module.named_parameters(recurse=False), module.named_buffers(recurse=False)):
            if isinstance(module, BatchNorm):
                out[f"{me_module}.bn.{key}"] = value
            elif key == "weight":
                out[f"{me_module}.kernel"] = value
            else:
                out[f"{me_module}.{key}"] = value.view(1, -1)
    return out


def test_round_trip_keeps_weights_config_and_predictions(tmp_path):
    torch.manual_seed(1)
    net = MinkUNet14()
    config = MOSConfig(max_range=35.0, min_range=1.0)
    path = save_checkpoint(tmp_path / "m.pt", net, config, {"source": "unit test"})
    assert [p.name for p in tmp_path.iterdir()] == ["m.pt"]  # no temp file left behind
    state, loaded_config, provenance = load_checkpoint(path)
    assert torch.load(path, weights_only=True)["format"] == FORMAT
    assert loaded_config == config and provenance == {"source": "unit test"}
    assert all(torch.equal(state[k], v) for k, v in net.state_dict().items())
    rng = np.random.default_rng(0)
    scan, map_points = rng.uniform(-20, 20, (500, 3)), rng.uniform(-20, 20, (600, 3))
    stamps = rng.integers(0, 5, 600)
    expected = ScanToMapMOS(config, net).predict(scan, map_points, stamps)
    got = ScanToMapMOS.from_checkpoint(path).predict(scan, map_points, stamps)
    assert all(np.array_equal(a, b) for a, b in zip(expected, got, strict=True))


def test_wrong_files_give_clear_errors(tmp_path):
    with pytest.raises(CheckpointError, match="no such file"):
        load_checkpoint(tmp_path / "missing.pt")
    (tmp_path / "text.pt").write_text("hello")
    with pytest.raises(CheckpointError, match="text.pt: not a torch checkpoint"):
        load_checkpoint(tmp_path / "text.pt")
    torch.save({"format": "other/2"}, tmp_path / "other.pt")
    with pytest.raises(CheckpointError, match="not a mosmap-mos/1 checkpoint"):
        load_checkpoint(tmp_path / "other.pt")
    torch.save({"state_dict": mapmos_layout(MinkUNet14())}, tmp_path / "mapmos.ckpt")
    with pytest.raises(CheckpointError, match="convert-mapmos"):
        ScanToMapMOS.from_checkpoint(tmp_path / "mapmos.ckpt")
    with pytest.raises(CheckpointError, match="other.pt: not a MapMOS checkpoint"):
        convert_mapmos_checkpoint(tmp_path / "other.pt", tmp_path / "out.pt")


def test_conversion_renames_minkowski_layout():
    torch.manual_seed(2)
    net = MinkUNet14()
    converted = mapmos_to_mosmap_state_dict(mapmos_layout(net))
    assert converted.keys() == net.state_dict().keys()
    assert all(torch.equal(converted[k], v) for k, v in net.state_dict().items())


def test_incomplete_mapmos_weights_are_rejected(tmp_path):
    state = mapmos_layout(MinkUNet14())
    del state["mos.MinkUNet.block3.0.conv2.kernel"]
    state["mos.MinkUNet.bn0.bn.weight"] = torch.ones(9)
    torch.save({"state_dict": state}, tmp_path / "broken.ckpt")
    with pytest.raises(CheckpointError, match=r"missing \['block3.conv2.weight'\].*misshaped \['bn0.weight"):
        convert_mapmos_checkpoint(tmp_path / "broken.ckpt", tmp_path / "out.pt")
    assert not (tmp_path / "out.pt").exists()


def _explode():
    raise AssertionError("a checkpoint's pickled objects must not be executed")


class _HyperParameters:
    """Stands for MapMOS's pickled config classes, which a mosmap install cannot import."""

    def __reduce__(self):
        return (_explode, ())


def test_lightning_extras_are_not_executed_and_conversion_runs(tmp_path, monkeypatch):
    torch.manual_seed(4)
    net = MinkUNet14()
    fake = types.ModuleType("mapmos_config_stand_in")
    fake._explode, fake._HyperParameters = _explode, _HyperParameters
    for name in ("mapmos", "mapmos.config", "mapmos.config.config"):
        monkeypatch.setitem(sys.modules, name, fake)
    monkeypatch.setattr(_explode, "__module__", "mapmos.config.config")
    payload = {"state_dict": mapmos_layout(net), "hyper_parameters": {"data": _HyperParameters()}}
    torch.save(payload, tmp_path / "lightning.ckpt")
    for name in ("mapmos", "mapmos.config", "mapmos.config.config"):
        monkeypatch.delitem(sys.modules, name)
    result = CliRunner().invoke(app, ["convert-mapmos", str(tmp_path / "lightning.ckpt"), str(tmp_path / "out.pt")])
    assert result.exit_code == 0, result.output
    state, config, provenance = load_checkpoint(tmp_path / "out.pt")
    assert config == MOSConfig() and provenance["file"] == "lightning.ckpt" and len(provenance["sha256"]) == 64
    assert all(torch.equal(state[k], v) for k, v in net.state_dict().items())


def test_cli_stores_the_chosen_range_crop(tmp_path):
    torch.save({"state_dict": mapmos_layout(MinkUNet14())}, tmp_path / "kitti.ckpt")
    for flags, crop in (([], 50.0), (["--max-range", "80"], 80.0), (["--no-crop"], None)):
        result = CliRunner().invoke(
            app, ["convert-mapmos", str(tmp_path / "kitti.ckpt"), str(tmp_path / "out.pt"), *flags]
        )
        assert result.exit_code == 0, result.output
        assert load_checkpoint(tmp_path / "out.pt")[1].max_range == crop


def test_cli_reports_a_file_that_is_not_mapmos(tmp_path):
    (tmp_path / "notes.ckpt").write_bytes(b"\x00\x01garbage")
    result = CliRunner().invoke(app, ["convert-mapmos", str(tmp_path / "notes.ckpt"), str(tmp_path / "out.pt")])
    assert result.exit_code == 1
    assert "notes.ckpt: not a torch checkpoint" in result.output
