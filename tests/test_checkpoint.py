"""Checkpoint round trip, clear errors for wrong files, weight averaging, MapMOS conversion and its CLI command."""

import hashlib
import itertools
import re
import sys
import types
import zipfile

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from mapping.cli import app
from mos import MOSConfig, ScanToMapMOS
from mos.checkpoint import (
    FORMAT,
    CheckpointError,
    average_checkpoints,
    convert_mapmos_checkpoint,
    load_checkpoint,
    mapmos_to_mosmap_state_dict,
    save_checkpoint,
)
from mos.network import MinkUNet14
from mos.sparse import BatchNorm
from tools import average_weights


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
    with pytest.raises(CheckpointError, match="text.pt: not a torch checkpoint: neither a zip archive nor a pickle"):
        load_checkpoint(tmp_path / "text.pt")
    (tmp_path / "empty.pt").write_bytes(b"")
    with pytest.raises(CheckpointError, match="empty.pt: not a torch checkpoint: the file is empty"):
        load_checkpoint(tmp_path / "empty.pt")
    torch.save({"format": "other/2"}, tmp_path / "whole.pt")
    (tmp_path / "cut.pt").write_bytes((tmp_path / "whole.pt").read_bytes()[:-100])
    with pytest.raises(CheckpointError, match="cut.pt: not a torch checkpoint: a damaged or truncated zip archive"):
        load_checkpoint(tmp_path / "cut.pt")
    with zipfile.ZipFile(tmp_path / "archive.pt", "w") as archive:
        archive.writestr("notes.txt", "not weights")
    with pytest.raises(CheckpointError, match="archive.pt: not a torch checkpoint: a zip archive but not a torch"):
        load_checkpoint(tmp_path / "archive.pt")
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


def _trained_looking(seed: int) -> MinkUNet14:
    """A network with random weights and random BatchNorm statistics, as if trained."""
    torch.manual_seed(seed)
    net = MinkUNet14()
    for module in net.modules():
        if isinstance(module, BatchNorm):
            module.running_mean.normal_()
            module.running_var.uniform_(0.5, 2.0)
            module.num_batches_tracked.fill_(seed)
    return net


def test_averaging_weighs_every_weight_and_batch_norm_statistic_by_its_share(tmp_path):
    config = MOSConfig()
    a = save_checkpoint(tmp_path / "a.pt", _trained_looking(1), config, {"step": 10, "train": ["d1", "d2"]})
    b = save_checkpoint(tmp_path / "b.pt", _trained_looking(2), config, {"step": 20, "train": ["d2", "d3"]})
    out = average_checkpoints([(a, 1.0), (b, 3.0)], tmp_path / "avg.pt")

    state, loaded_config, provenance = load_checkpoint(out)
    sa, sb = load_checkpoint(a)[0], load_checkpoint(b)[0]
    assert loaded_config == config
    for key, value in state.items():
        if value.is_floating_point():
            assert torch.allclose(value, 0.25 * sa[key] + 0.75 * sb[key], atol=1e-6), key
        else:
            assert torch.equal(value, torch.maximum(sa[key], sb[key])), key
    hashes = [hashlib.sha256(part.read_bytes()).hexdigest() for part in (a, b)]
    assert provenance["averaged_from"] == [
        {"file": "a.pt", "sha256": hashes[0], "share": 0.25},  # by name and hash: no folder of this machine
        {"file": "b.pt", "sha256": hashes[1], "share": 0.75},
    ]
    assert [(r["file"], r["sha256"], r["step"]) for r in provenance["runs"]] == [
        ("a.pt", hashes[0], 10),
        ("b.pt", hashes[1], 20),
    ]
    assert provenance["train"] == ["d1", "d2", "d3"]


def test_averaging_refuses_different_crops_bad_shares_and_overwriting_an_input(tmp_path):
    a = save_checkpoint(tmp_path / "a.pt", MinkUNet14(), MOSConfig(), {})
    b = save_checkpoint(tmp_path / "b.pt", MinkUNet14(), MOSConfig(max_range=None), {})
    with pytest.raises(CheckpointError, match="b.pt: MOS config"):
        average_checkpoints([(a, 1.0), (b, 1.0)], tmp_path / "avg.pt")
    for share in (0.0, -1.0, float("nan"), float("inf")):
        with pytest.raises(ValueError, match=f"a.pt: share {share} is not a positive number"):
            average_checkpoints([(a, share)], tmp_path / "avg.pt")
    assert not (tmp_path / "avg.pt").exists()
    with pytest.raises(ValueError, match="the output is one of the checkpoints"):
        average_checkpoints([(a, 1.0), (tmp_path / "." / "a.pt", 1.0)], a)
    assert load_checkpoint(a)[1] == MOSConfig()  # the input is untouched


def test_average_weights_tool_reads_shares_and_reports_bad_parts_in_one_line(tmp_path, monkeypatch, capsys):
    a = save_checkpoint(tmp_path / "a.pt", _trained_looking(1), MOSConfig(), {})
    b = save_checkpoint(tmp_path / "b.pt", _trained_looking(2), MOSConfig(), {})
    monkeypatch.setattr(sys, "argv", ["average_weights", str(tmp_path / "avg.pt"), f"{a}:0.5", str(b)])
    average_weights.main()
    assert [p["share"] for p in load_checkpoint(tmp_path / "avg.pt")[2]["averaged_from"]] == [1 / 3, 2 / 3]

    monkeypatch.setattr(sys, "argv", ["average_weights", str(tmp_path / "x.pt"), f"{a}:half"])
    with pytest.raises(SystemExit):
        average_weights.main()
    assert "the share after ':' must be a number" in capsys.readouterr().err
    monkeypatch.setattr(sys, "argv", ["average_weights", str(tmp_path / "x.pt"), str(tmp_path / "missing.pt")])
    with pytest.raises(SystemExit, match="missing.pt: no such file"):
        average_weights.main()
    assert not (tmp_path / "x.pt").exists()
