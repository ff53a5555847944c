"""Provenance of the shipped weights: mos/weights/default.json (schema 2), from a checkpoint's provenance.

    python -m tools.provenance    # rewrite default.json (and a schema-1 default.pt's provenance) in schema 2

`weights_document(weights, provenance, **shipped)` is default.json, what `tools.ship_weights` writes: the weights'
file name and SHA-256, the training drives of the whole lineage, the validation drives, one flat list of
the runs behind the weights (parents first, the weights themselves last; see mos.checkpoint), what the ship
tool measured and decided, and notes on what the fields mean and what was never recorded. Strict JSON: a
NaN or infinite number is null. Drives are named by what regenerates them (`mosmap simulate` with this
sensor, seed, scans and layout; `simulator` names the simulator's version), checkpoints by file name and hash.

`upgrade(provenance)` turns any checkpoint provenance into that form. Older checkpoints (schema 1) nested
each parent's record inside its child's `started_from` / `averaged_from` (13 levels deep in the weights
shipped in December 2026) and named checkpoints and drives by absolute paths of the machine that trained
them: their checkpoints become paths below the folder they all shared, with a null hash (none was
recorded), and their drives (DATA/{train,val}/<sensor>-s<seed>-n<scans>, tools/make_training_drives.py's
names) drive records whose simulator is DATA's name and whose layout is the one the seed draws.
"""

import json
import os
import re
from pathlib import Path

from mapping.simulation.drive import draw_layout
from mos.checkpoint import (
    RUN_KEYS,
    drive_record,
    load_checkpoint,
    merged_runs,
    network_from_state_dict,
    runs_behind,
    save_checkpoint,
)
from mos.predictor import DEFAULT_WEIGHTS
from mosmap_common import strict_json, write_json_atomic

SCHEMA = 2
SOURCE = "mosmap train on simulated drives (tools/make_training_drives.py)"
# What tools.ship_weights measured and decided, beside the lineage.
SHIPPED = (
    "git_commit",
    "forced",
    "overrode",
    "val_drives",
    "validation_during_training",
    "validation",
    "recall_by_behaviour",
    "real_check",
)
REF_KEYS = {"file", "sha256", "share"}  # a parent named in place; any other key: a schema-1 record nested in place
SCHEMA1_DRIVE = re.compile(r"(?:^|/)([^/]+)/(?:train|val)/([^/]+)-s(\d+)-n(\d+)(?:/sequences/\d+)?/?$")
# Data folders simulated before per-seed street layouts (commit 839cb26): one street grid, no layout to name.
BEFORE_LAYOUTS = ("sim-v2",)
NOTES = {
    "weights": (
        "the shipped file and its SHA-256; shipped_from: the checkpoint tools.ship_weights scored and copied "
        "(same tensors, other provenance; null: not recorded before schema 2)"
    ),
    "drives": (
        "a simulated drive is (sensor, seed, scans, layout, simulator): `mosmap simulate OUT --sensor SENSOR "
        "--scans SCANS --seed SEED` at the simulator's version regenerates it (tools/make_training_drives.py writes "
        "DATA/{train,val}/SENSOR-sSEED-nSCANS); any other drive is named relative to the real-scan folder"
    ),
    "simulator": (
        "the name of the data folder the drive was simulated into (DATA of tools/make_training_drives.py), named "
        "by the trainer after the simulator's version; the git commit that simulated each folder was not recorded"
    ),
    "layout": (
        "the street layout; for the drives of schema-1 records (runs before schema 2) derived from the seed with "
        "mapping.simulation.drive.draw_layout, the layout the simulator draws when none is given, as "
        "tools/make_training_drives.py runs it (unchanged since layouts came, commit 839cb26; the drives' own "
        "agents.json were not at hand to confirm it); null for sim-v2, simulated before per-seed layouts"
    ),
    "runs": (
        "every checkpoint behind the weights, parents first, the shipped weights last: file (runs before schema 2: "
        "its path below the runs folder they shared), sha256 (null where none was recorded: runs before schema 2), "
        "started_from / averaged_from (parents, by file and sha256, with their shares), counters (step, epoch, "
        "samples_seen, wall_s), train_drives / val_drives (the run's own; null where not recorded: runs before "
        "schema 2 recorded only the lineage's union, train_drives at the top) and train_config"
    ),
    "sim-v2": (
        "the v1 weights' 15 training drives include 5 of sim-v2's validation set (seeds 900001-900005); "
        "the validation drives share those seeds but are sim-v4's, simulated with layouts"
    ),
}


def weights_document(weights: Path, provenance: dict, **shipped) -> dict:
    """default.json (schema 2) for the shipped checkpoint `weights`, whose provenance is `provenance` (any schema);
    `shipped`: what tools.ship_weights measured and decided (val_drives, forced, overrode, validation, ...)."""
    provenance = upgrade(provenance)
    runs = [
        {"file": r["file"], "sha256": r["sha256"], **{k: r.get(k) for k in RUN_KEYS}}
        for r in runs_behind(weights, provenance)
    ]
    shipped_weights = {**{k: runs[-1][k] for k in ("file", "sha256")}, "shipped_from": provenance.get("shipped_from")}
    head = {"schema": SCHEMA, "notes": NOTES, "weights": shipped_weights, "source": SOURCE}
    head["git_commit"] = shipped.pop("git_commit", None)
    return strict_json({**head, "train_drives": provenance.get("train", []), **shipped, "runs": runs})


def upgrade(provenance: dict, names: dict[str, str] | None = None) -> dict:
    """`provenance` in schema 2 (a schema-2 record comes back as it was, with `schema` and `runs`)."""
    names = _schema1_names(provenance) if names is None else names
    parents = _parents(provenance)
    nested = [_runs(parent, names) for parent in parents if set(parent) - REF_KEYS]
    out = {
        **provenance,
        "schema": SCHEMA,
        "runs": merged_runs(*(_runs(r, names) for r in provenance.get("runs", [])), *nested),
    }
    if provenance.get("started_from"):
        out["started_from"] = _ref(provenance["started_from"], names)
    if provenance.get("averaged_from"):
        out["averaged_from"] = [_ref(parent, names) for parent in provenance["averaged_from"]]
    if "val" in out:  # schema 1: mosmap train's validation drives
        out["val_drives"] = out.pop("val")
    for key in ("train", "train_drives", "val_drives"):
        if key in out:
            out[key] = [drive(entry) for entry in out[key]]
    return out


def drive(entry: dict | str) -> dict:
    """A drive record (mos.checkpoint.drive_record) for a record, or for a schema-1 path: read from the drive's
    agents.json where it is at hand, else from make_training_drives' folder names."""
    if isinstance(entry, dict):
        return entry
    for folder in (Path(entry), Path(entry) / "sequences" / "00"):
        if (folder / "agents.json").is_file():
            return drive_record(folder)
    match = SCHEMA1_DRIVE.search(entry)
    if match is None:
        return drive_record(entry)  # not simulated: named relative to the real-scan folder
    simulator, sensor, seed, scans = match[1], match[2], int(match[3]), int(match[4])
    layout = None if simulator in BEFORE_LAYOUTS else draw_layout(seed)
    return {"sensor": sensor, "seed": seed, "scans": scans, "layout": layout, "simulator": simulator}


def _parents(record: dict) -> list[dict]:
    return ([record["started_from"]] if record.get("started_from") else []) + list(record.get("averaged_from") or [])


def _runs(record: dict, names: dict[str, str]) -> list[dict]:
    """The runs behind a lineage record (schema 1: nested; schema 2: flat) and then the record itself."""
    record = upgrade(record, names)
    own = {"file": names.get(record["file"], record["file"]), "sha256": record.get("sha256")}
    return merged_runs(record["runs"], [{**own, **{k: record[k] for k in RUN_KEYS if k in record}}])


def _ref(parent: dict, names: dict[str, str]) -> dict:
    ref = {"file": names.get(parent["file"], parent["file"]), "sha256": parent.get("sha256")}
    return {**ref, "share": parent["share"]} if "share" in parent else ref


def _schema1_names(provenance: dict) -> dict[str, str]:
    """Each checkpoint path of a schema-1 lineage -> its path below the folder all of them share."""
    paths = [f for f in _files(provenance) if os.path.isabs(f)]
    root = os.path.commonpath([os.path.dirname(f) for f in paths]) if paths else ""
    return {f: os.path.relpath(f, root) for f in paths}


def _files(record: dict) -> list[str]:
    return [f for p in _parents(record) + list(record.get("runs", [])) for f in [p["file"], *_files(p)]]


def main() -> None:
    """Rewrite default.json from default.pt's provenance and what default.json says of the shipping, both in
    schema 2 (default.pt's tensors untouched; its provenance rewritten only when it is schema 1)."""
    target = DEFAULT_WEIGHTS.with_suffix(".json")
    old = json.loads(target.read_text())
    state_dict, config, provenance = load_checkpoint(DEFAULT_WEIGHTS)
    if provenance.get("schema") != SCHEMA:
        provenance = upgrade(provenance)
        save_checkpoint(DEFAULT_WEIGHTS, network_from_state_dict(state_dict, str(DEFAULT_WEIGHTS)), config, provenance)
    shipped = {**{k: old.get(k) for k in SHIPPED}, "val_drives": [drive(v) for v in old["val_drives"]]}
    write_json_atomic(target, weights_document(DEFAULT_WEIGHTS, provenance, **shipped))
    print(f"wrote {target}")


if __name__ == "__main__":
    main()
