"""Provenance of the shipped weights: mos/weights/default.json is strict schema-2 JSON naming drives by what
regenerates them and checkpoints by name and hash, in one flat list of runs; tools.provenance converts the
nested, path-naming records of older checkpoints; mos.checkpoint.drive_record names a drive."""

import hashlib
import json
import os
import re

import pytest

from mapping.simulation import simulate
from mapping.simulation.drive import draw_layout, simulator_version
from mapping.simulation.layouts import LAYOUTS
from mapping.simulation.sensors import SENSORS
from mos import MOSConfig, checkpoint
from mos.checkpoint import drive_record, load_checkpoint, save_checkpoint
from mos.network import MinkUNet14
from mos.predictor import DEFAULT_WEIGHTS
from mosmap_common import write_json_atomic
from tools.provenance import SCHEMA, SHIPPED, upgrade, weights_document

DEFAULT_JSON = DEFAULT_WEIGHTS.with_suffix(".json")
DRIVE_KEYS = {"sensor", "seed", "scans", "layout", "simulator"}


def parse_strict(text: str):
    """json.loads that refuses NaN and Infinity (Python's json reads them; strict JSON has neither)."""

    def refuse(constant: str):
        raise ValueError(f"not strict JSON: {constant}")

    return json.loads(text, parse_constant=refuse)


def strings(value) -> list[str]:
    """Every string in a JSON value, keys included."""
    if isinstance(value, str):
        return [value]
    if isinstance(value, dict):
        return [s for k, v in value.items() for s in [k, *strings(v)]]
    if isinstance(value, list):
        return [s for v in value for s in strings(v)]
    return []


def absolute_paths(value) -> list[str]:
    """The strings of `value` that hold an absolute path (POSIX, Windows or home-relative)."""
    path = re.compile(r"(^|[\s'\"(=])(/[A-Za-z0-9_.-]+/|~/|[A-Za-z]:\\)")
    return [s for s in strings(value) if os.path.isabs(s) or path.search(s)]


def sha256(path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def test_strict_json_refuses_nan_and_absolute_paths_are_found():
    with pytest.raises(ValueError, match="NaN"):
        parse_strict('{"false_positive_rate": NaN}')
    assert absolute_paths({"a": ["x/y", "see /" + "work/data/sim-v5", "../shared/data"]}) == [
        "see /" + "work/data/sim-v5"
    ]


def test_default_json_is_strict_schema_2_json_without_absolute_paths():
    document = parse_strict(DEFAULT_JSON.read_text())
    assert document["schema"] == SCHEMA == 2
    assert absolute_paths(document) == []


def test_default_json_names_the_shipped_weights_and_one_flat_list_of_runs_behind_them():
    document = parse_strict(DEFAULT_JSON.read_text())
    assert document["weights"]["file"] == DEFAULT_WEIGHTS.name and document["weights"]["sha256"] == sha256(
        DEFAULT_WEIGHTS
    )
    runs = document["runs"]
    assert (runs[-1]["file"], runs[-1]["sha256"]) == (DEFAULT_WEIGHTS.name, sha256(DEFAULT_WEIGHTS))
    names = [(run["file"], run["sha256"]) for run in runs]
    assert len(set(names)) == len(names)
    for index, run in enumerate(runs):
        parents = ([run["started_from"]] if run["started_from"] else []) + (run["averaged_from"] or [])
        for parent in parents:  # named by file and hash, listed before the run
            assert (parent["file"], parent["sha256"]) in names[:index], (run["file"], parent)
            assert set(parent) <= {"file", "sha256", "share"}
        if run["averaged_from"]:
            assert sum(parent["share"] for parent in run["averaged_from"]) == pytest.approx(1.0)
    assert {run["source"] for run in runs} == {"mosmap train", "average of mosmap checkpoints"}


def test_default_json_drives_are_what_regenerates_them():
    document = parse_strict(DEFAULT_JSON.read_text())
    drives = document["train_drives"] + document["val_drives"]
    assert document["train_drives"] and document["val_drives"]
    for drive in drives:
        assert set(drive) == DRIVE_KEYS and drive["sensor"] in SENSORS and drive["simulator"].startswith("sim-v")
        if drive["layout"] is None:
            assert drive["simulator"] == "sim-v2"  # simulated before per-seed layouts
        else:
            assert drive["layout"] in LAYOUTS and drive["layout"] == draw_layout(drive["seed"])
    assert len({json.dumps(drive, sort_keys=True) for drive in document["train_drives"]}) == len(
        document["train_drives"]
    )


def test_default_pt_provenance_is_schema_2_and_regenerates_default_json():
    provenance = load_checkpoint(DEFAULT_WEIGHTS)[2]
    assert provenance["schema"] == SCHEMA and absolute_paths(provenance) == []
    document = parse_strict(DEFAULT_JSON.read_text())
    shipped = {k: document[k] for k in SHIPPED}
    regenerated = json.loads(json.dumps(weights_document(DEFAULT_WEIGHTS, provenance, **shipped)))
    assert regenerated == document


def test_a_nested_schema_1_lineage_becomes_one_flat_list_by_name_without_paths(tmp_path):
    runs = "/" + "work/runs"
    drive = "/" + "work/data/sim-v6/train/livox-avia-s3019-n150/sequences/00"
    old_drive = "/" + "work/data/sim-v2/val/hdl64-s900001-n80/sequences/00"
    v1 = {"file": f"{runs}/recal/v1.pt", "source": "mosmap train", "step": 1200}
    mix = {"file": f"{runs}/mix.pt", "source": "average of mosmap checkpoints", "averaged_from": [{**v1, "share": 1.0}]}
    fine_tune = {"file": f"{runs}/v2/last.pt", "source": "mosmap train", "step": 30, "wall_s": 60.0}
    schema1 = {
        "source": "average of mosmap checkpoints",
        "averaged_from": [{**mix, "share": 0.5}, {**fine_tune, "started_from": mix, "share": 0.5}],
        "train": [drive, old_drive, "../shared/data/kitti_city_22"],
        "validation": {"queue": {"false_positive_rate": float("nan")}},
    }
    upgraded = upgrade(schema1)
    assert [(r["file"], r["sha256"], r.get("step")) for r in upgraded["runs"]] == [
        ("recal/v1.pt", None, 1200),  # below the folder all checkpoints shared; no hash was recorded
        ("mix.pt", None, None),
        ("v2/last.pt", None, 30),
    ]
    assert upgraded["runs"][1]["averaged_from"] == [{"file": "recal/v1.pt", "sha256": None, "share": 1.0}]
    assert upgraded["runs"][2]["started_from"] == {"file": "mix.pt", "sha256": None}
    assert upgraded["averaged_from"] == [
        {"file": "mix.pt", "sha256": None, "share": 0.5},
        {"file": "v2/last.pt", "sha256": None, "share": 0.5},
    ]
    assert upgraded["train"] == [
        {"sensor": "livox-avia", "seed": 3019, "scans": 150, "layout": draw_layout(3019), "simulator": "sim-v6"},
        {"sensor": "hdl64", "seed": 900001, "scans": 80, "layout": None, "simulator": "sim-v2"},
        {"name": "kitti_city_22"},
    ]
    assert upgrade(upgraded) == upgraded
    weights = save_checkpoint(tmp_path / "default.pt", MinkUNet14(), MOSConfig(), upgraded)
    write_json_atomic(tmp_path / "default.json", weights_document(weights, upgraded, validation=schema1["validation"]))
    document = parse_strict((tmp_path / "default.json").read_text())
    assert document["validation"] == {"queue": {"false_positive_rate": None}}  # strict JSON: NaN is null
    assert [r["file"] for r in document["runs"]] == ["recal/v1.pt", "mix.pt", "v2/last.pt", "default.pt"]
    assert absolute_paths(document) == []


def test_drive_record_names_a_simulated_drive_by_sensor_seed_scans_layout_and_simulator(tmp_path, monkeypatch):
    """The simulator's version from agents.json; for drives simulated before it was recorded, the data folder."""
    root = tmp_path / "sim-v9" / "train" / "vlp32-s6-n2"
    simulate(root, "vlp32", 2, seed=6)
    version = simulator_version()
    assert version.startswith("mosmap ")
    expected = {"sensor": "vlp32", "seed": 6, "scans": 2, "layout": draw_layout(6), "simulator": version}
    assert drive_record(root / "sequences" / "00") == expected
    agents = root / "sequences" / "00" / "agents.json"
    document = json.loads(agents.read_text())
    del document["simulator"]
    agents.write_text(json.dumps(document))
    assert drive_record(root / "sequences" / "00") == {**expected, "simulator": "sim-v9"}
    (tmp_path / "elsewhere").mkdir()
    (root / "sequences" / "00").rename(tmp_path / "elsewhere" / "00")  # not where make_training_drives puts drives
    assert drive_record(tmp_path / "elsewhere" / "00") == {**expected, "simulator": None}
    monkeypatch.setattr(checkpoint, "DATA", tmp_path / "data")
    assert drive_record(tmp_path / "data" / "kitti" / "sequences" / "07") == {"name": "kitti/sequences/07"}
    assert drive_record(tmp_path / "other" / "kitti" / "sequences" / "07") == {"name": "kitti/sequences/07"}
    assert drive_record(tmp_path / "other" / "city_22") == {"name": "city_22"}


def test_averaging_a_fine_tune_with_its_start_lists_each_run_once(tmp_path):
    start = save_checkpoint(tmp_path / "start.pt", MinkUNet14(), MOSConfig(), {"source": "mosmap train", "step": 5})
    behind = checkpoint.runs_behind(start, load_checkpoint(start)[2])
    tuned = {"source": "mosmap train", "step": 9, "started_from": {k: behind[-1][k] for k in ("file", "sha256")}}
    tuned = save_checkpoint(tmp_path / "tuned.pt", MinkUNet14(), MOSConfig(), {**tuned, "runs": behind})
    average = checkpoint.average_checkpoints([(start, 1.0), (tuned, 1.0)], tmp_path / "average.pt")
    provenance = load_checkpoint(average)[2]
    assert [(r["file"], r["step"]) for r in provenance["runs"]] == [("start.pt", 5), ("tuned.pt", 9)]
    assert provenance["runs"][1]["started_from"] == {"file": "start.pt", "sha256": sha256(start)}
    document = weights_document(average, provenance)
    assert [r["file"] for r in document["runs"]] == ["start.pt", "tuned.pt", "average.pt"]
    assert upgrade(provenance)["runs"] == provenance["runs"]
