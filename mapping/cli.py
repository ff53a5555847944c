"""The `mosmap` command line. Commands import their heavy dependencies lazily to keep start-up fast.

Help is click's plain layout (typer's rich one prints a `<bool>` placeholder beside flags, which take no
value), and commands are `Command`s, whose usage lines name arguments as the README does (`OUT`).
Bad input ends in one line on stderr that names the file or the argument, and exit status 1 or 2.
"""

import contextlib
import warnings
from pathlib import Path

import typer
from typer.core import TyperCommand

app = typer.Typer(
    help="Turn recorded LiDAR drives into clean static maps and meshes.", no_args_is_help=True, rich_markup_mode=None
)


class Command(TyperCommand):
    """A command whose usage line reads `mosmap simulate [OPTIONS] OUT`, not typer's `{out}`."""

    def collect_usage_pieces(self, ctx: typer.Context) -> list[str]:
        arguments = [p for p in self.get_params(ctx) if p.param_type_name == "argument"]
        names = [(p.metavar or p.name.upper()) + ("..." if p.nargs != 1 else "") for p in arguments]
        return ([self.options_metavar] if self.options_metavar else []) + names


def fail(error: Exception | str, status: int = 1) -> None:
    """End the command with `error: MESSAGE` on stderr (the message names the file) and exit `status`
    (2 for unusable arguments, as click's own usage errors)."""
    typer.echo(f"error: {error}", err=True)
    raise typer.Exit(status)


@app.callback()
def main() -> None:
    """mosmap: KISS-ICP registration, Scan2Map moving object segmentation, volumetric belief, TSDF meshes."""
    # numba says this on every run where the system's TBB is older than it wants; it then uses OpenMP.
    warnings.filterwarnings("ignore", message="The TBB threading layer requires TBB version")


@app.command(cls=Command)
def version() -> None:
    """Print the installed mosmap version."""
    from importlib.metadata import version as dist_version

    typer.echo(dist_version("mosmap"))


SENSOR_NAMES = ("hdl64", "vlp32", "os1-128", "livox-mid40", "livox-avia")
LAYOUT_NAMES = ("grid", "angled", "curved", "arterial")


@app.command(cls=Command)
def simulate(
    out: Path = typer.Argument(..., metavar="OUT", help="SemanticKITTI root to write (OUT/sequences/00/...)."),
    sensor: str = typer.Option("hdl64", "--sensor", "-s", help=f"LiDAR model: {', '.join(SENSOR_NAMES)}."),
    scans: int = typer.Option(100, "--scans", "-n", help="Number of scans (sweeps) to simulate."),
    seed: int = typer.Option(0, "--seed", help="Random seed (0 or more); the same seed gives the same bytes."),
    overwrite: bool = typer.Option(
        False,
        "--overwrite",
        help="Replace a sequence in OUT that simulate did not write (an earlier simulated drive is always replaced).",
    ),
    layout: str = typer.Option(
        None, "--layout", help=f"Street layout: {', '.join(LAYOUT_NAMES)} (default: drawn from the seed)."
    ),
) -> None:
    """Simulate a labelled drive through a procedural street scene with moving and parked agents."""
    from mapping.simulation.drive import check_arguments

    try:
        check_arguments(out, sensor, scans, seed, overwrite, layout)
    except FileExistsError as error:
        fail(f"{error} (pass --overwrite to replace it)", status=2)
    except ValueError as error:
        fail(error, status=2)
    from rich.console import Console
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

    from mapping.simulation import simulate as run_simulation

    try:
        with Progress(
            TextColumn("[bold]simulate[/] {task.description}"),
            BarColumn(),
            MofNCompleteColumn(),
            TimeRemainingColumn(),
            console=Console(stderr=True),
        ) as bar:
            task = bar.add_task(f"{sensor} seed {seed}", total=scans)
            folder = run_simulation(
                out,
                sensor,
                scans,
                seed,
                progress=lambda done, _total: bar.update(task, completed=done),
                overwrite=overwrite,
                layout=layout,
            )
    except OSError as error:
        fail(f"{out}: cannot write the drive: {error.strerror or error}")
    typer.echo(f"wrote {scans} scan{'' if scans == 1 else 's'} to {folder}")


def _sequences(paths: list[Path], names: str | None) -> list:
    """SemanticKittiSequence of every path: a sequence folder (DIR/velodyne) or a root (its sequences/NN)."""
    from mapping.io.semantic_kitti import DataError, SemanticKittiSequence, root_sequences

    wanted = None if names is None else {n.strip().zfill(2) for n in names.split(",") if n.strip()}
    found = []
    for path in paths:
        if (path / "velodyne").is_dir():
            found.append(SemanticKittiSequence(path))
        elif (path / "sequences").is_dir():
            found += [
                SemanticKittiSequence(path, name) for name in root_sequences(path) if wanted is None or name in wanted
            ]
        else:
            raise DataError(
                f"{path}: neither a SemanticKITTI root (ROOT/sequences/NN) nor a sequence folder (DIR/velodyne)"
            )
    return found


def _shared_sequence(train_sequences: list, val_sequences: list) -> Path | None:
    """The first training sequence folder that is also a validation one (resolved paths), else None."""
    validation = {s.folder.resolve() for s in val_sequences}
    return next((s.folder for s in train_sequences if s.folder.resolve() in validation), None)


@app.command(cls=Command)
def train(
    data: list[Path] = typer.Argument(
        ..., help="Training drives: SemanticKITTI roots (ROOT/sequences/NN) or sequence folders."
    ),
    out: Path = typer.Option(
        ..., "--out", "-o", help="Folder for best.pt, last.pt, train_state.pt, config.yaml, history.jsonl."
    ),
    val: list[Path] = typer.Option(
        ...,
        "--val",
        help="Validation drives (same forms): repeat the option, --val A --val B (--val A B makes B a training drive).",
    ),
    sequences: str | None = typer.Option(
        None, "--sequences", help="Comma-separated sequences to take from training roots (default: all)."
    ),
    val_sequences: str | None = typer.Option(
        None, "--val-sequences", help="Comma-separated sequences to take from validation roots."
    ),
    config_file: Path | None = typer.Option(
        None, "--config", help="YAML with TrainConfig fields; the options below override it."
    ),
    resume: bool = typer.Option(False, "--resume", help="Continue from OUT/train_state.pt."),
    init_weights: Path | None = typer.Option(
        None, "--init-weights", help="Start from these mosmap weights (fresh optimiser)."
    ),
    cache: Path | None = typer.Option(None, "--cache", help="Replayed-drive cache folder (default OUT/cache)."),
    max_hours: float | None = typer.Option(None, "--max-hours", help="Stop after this many hours (checkpoints first)."),
    max_steps: int | None = typer.Option(None, "--max-steps", help="Stop after this many optimiser steps."),
    epochs: int | None = typer.Option(None, "--epochs", help="Number of epochs."),
    epoch_samples: int | None = typer.Option(None, "--epoch-samples", help="Samples an epoch (default: all)."),
    batch_size: int | None = typer.Option(None, "--batch-size", help="Samples a step."),
    lr: float | None = typer.Option(None, "--lr", help="Adam learning rate."),
    seed: int | None = typer.Option(None, "--seed", help="Seed of sample order and augmentation."),
    threads: int | None = typer.Option(
        None, "--threads", min=1, help="torch and numba threads (default: theirs; 1 where other jobs share the cores)."
    ),
) -> None:
    """Train the Scan2Map MOS network on labelled drives (simulated or SemanticKITTI)."""
    import yaml
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    from mapping.training_data import load_replayed
    from mos.checkpoint import drive_record
    from mos.train import STATE, TrainConfig
    from mos.train import train as run_training
    from mosmap_common import DataError, set_thread_count, write_text_atomic

    try:
        base = yaml.safe_load(config_file.read_text()) if config_file else {}
        overrides = {
            "max_hours": max_hours,
            "max_steps": max_steps,
            "epochs": epochs,
            "epoch_samples": epoch_samples,
            "batch_size": batch_size,
            "lr": lr,
            "seed": seed,
        }
        config = TrainConfig(**{**(base or {}), **{k: v for k, v in overrides.items() if v is not None}})
        train_sequences, val_sequences_found = _sequences(data, sequences), _sequences(val, val_sequences)
    except (OSError, yaml.YAMLError, ValueError) as error:
        fail(error)
    if not train_sequences or not val_sequences_found:
        fail("no training or no validation sequence found")
    shared = _shared_sequence(train_sequences, val_sequences_found)
    if shared is not None:
        fail(
            f"{shared} is both a training and a validation drive "
            "(repeat --val for each validation drive: --val A --val B)",
            status=2,
        )
    if resume and not (out / STATE).is_file():
        fail(f"{out / STATE}: nothing to resume")
    if resume and init_weights is not None:
        fail(
            f"--init-weights {init_weights}: --resume continues {out / STATE}'s weights; pass one of the two", status=2
        )
    if not resume and (out / STATE).is_file():
        fail(f"{out}: holds a training run; pass --resume to continue it, or choose another --out", status=2)
    set_thread_count(threads)  # numba's too: a numba parallel call resets OpenMP's count, which torch then takes
    cache_dir = cache or out / "cache"
    document = {
        "train": [str(s.folder) for s in train_sequences],
        "val": [str(s.folder) for s in val_sequences_found],
        "config": config.model_dump(),
    }
    write_text_atomic(out / "config.yaml", yaml.safe_dump(document, sort_keys=False))
    columns = (
        TextColumn("[bold]{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TimeElapsedColumn(),
        TextColumn("{task.fields[info]}"),
    )
    with Progress(*columns) as bar:
        replayed = {}
        for role, found in (("train", train_sequences), ("val", val_sequences_found)):
            for sequence in found:
                task = bar.add_task(f"replay {sequence.folder}", total=len(sequence), info="")
                try:
                    replayed.setdefault(role, []).append(
                        load_replayed(
                            sequence, cache_dir, progress=lambda done, _n, task=task: bar.update(task, completed=done)
                        )
                    )
                except DataError as error:
                    fail(error)
                bar.remove_task(task)
        task = bar.add_task("train", total=config.max_steps, info="")
        shown = {"val": "", "loss": None, "step": ""}

        def show(update: dict) -> None:
            if "val" in update:
                v = update["val"]
                shown["val"] = f"val IoU scan {v['scan']['iou']:.1f} map {v['map']['iou']:.1f}"
                bar.console.print(f"epoch {update['epoch']} step {update['step']}: {shown['val']}")
            else:
                if update["loss"] == update["loss"]:
                    shown["loss"] = (
                        update["loss"] if shown["loss"] is None else 0.98 * shown["loss"] + 0.02 * update["loss"]
                    )
                loss = "-" if shown["loss"] is None else f"{shown['loss']:.4f}"
                shown["step"] = f"epoch {update['epoch']} loss {loss} {update['samples_per_s']:.1f} samples/s "
                bar.update(task, completed=update["step"])
            bar.update(task, info=shown["step"] + shown["val"])

        provenance = {
            "source": "mosmap train",
            "train_drives": [drive_record(s.folder) for s in train_sequences],
            "val_drives": [drive_record(s.folder) for s in val_sequences_found],
        }
        record = run_training(
            replayed["train"],
            replayed["val"],
            out,
            config,
            resume=resume,
            init_weights=init_weights,
            provenance=provenance,
            on_step=show,
        )
    typer.echo(f"wrote {out / 'best.pt'} and {out / 'last.pt'}; last epoch: {record.get('validation')}")


def _progress_bar():
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

    return Progress(
        TextColumn("[bold]{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TextColumn("{task.fields[hz]}"),
        TimeRemainingColumn(),
    )


def _run_with_bar(data: Path, out: Path, config, overwrite: bool = False, resume: bool = False) -> dict:
    """`mapping.pipeline.run_drive` with a progress bar (scans, Hz, resident memory, tiles on disk): the metrics,
    or DataError / FileExistsError."""
    from mapping.pipeline import run_drive

    def show(p) -> None:
        status = f"{p.hz:.2f} Hz  {p.memory_mb / 1024:.1f} GB  {p.tiles_on_disk} tiles on disk"
        bar.update(task, completed=p.done, total=p.total, hz=status)

    with _progress_bar() as bar:
        task = bar.add_task(f"run {data.absolute().name}", total=None, hz="")
        return run_drive(data, out, config, overwrite, progress=show, resume=resume)


def _pipeline_config(config: str | None, overrides: dict[str, object], settings: list[str] | None = None):
    """PipelineConfig from `config` (a YAML file or a preset name; None: the defaults) with the command line's
    options (dotted field -> value, None: not given) and `--set KEY=VALUE` settings (YAML values) laid over it."""
    import yaml

    from mapping.pipeline import PipelineConfig

    base = PipelineConfig.load(config) if config else PipelineConfig()
    overrides = {key: value for key, value in overrides.items() if value is not None}
    for setting in settings or []:
        key, equals, value = setting.partition("=")
        if not equals:
            raise ValueError(f"--set {setting}: expected SECTION.FIELD=VALUE, e.g. --set tsdf.voxel_size=0.2")
        overrides = {**overrides, key.strip(): yaml.safe_load(value)}
    return base.with_overrides(overrides)


@app.command(cls=Command)
def run(
    data: Path = typer.Argument(
        ...,
        metavar="DATA",
        help="A SemanticKITTI sequence folder or root, a DynamicMap folder (DIR/pcd), a ROS bag (.bag, .mcap, ROS 2 "
        "folder), or a kiss-icp dataloader's input.",
    ),
    out: Path = typer.Option(
        ..., "--out", "-o", help="Output folder (meshes/, labels/, static_map.ply, report.md, ...)."
    ),
    config_file: str | None = typer.Option(
        None,
        "--config",
        metavar="FILE|PRESET",
        help="PipelineConfig YAML, or a preset: kitti-hdl64, ouster, livox. The options below override it.",
    ),
    settings: list[str] = typer.Option(
        [], "--set", metavar="KEY=VALUE", help="Any PipelineConfig field, e.g. --set tsdf.voxel_size=0.2 (repeat)."
    ),
    weights: Path | None = typer.Option(
        None, "--weights", help="mosmap MOS checkpoint (default: the shipped weights) [mos.weights]"
    ),
    baselines: bool = typer.Option(
        None, "--baselines", help="Also build the 4DMOS-style mesh and labels [outputs.baselines]"
    ),
    n_scans: int | None = typer.Option(None, "-n", "--n-scans", min=1, help="Process at most N scans [data.n_scans]"),
    jump: int | None = typer.Option(None, "--jump", min=0, help="Start at scan K [data.first]"),
    dataloader: str | None = typer.Option(
        None,
        "--dataloader",
        help="rosbag or mcap (ROS 1/2 bags, mosmap's reader), or a kiss-icp dataloader (generic, kitti, ouster, ...) "
        "[data.dataloader]",
    ),
    sequence: str | None = typer.Option(
        None, "--sequence", help="Sequence of a SemanticKITTI root or dataloader [data.sequence]"
    ),
    topic: str | None = typer.Option(
        None, "--topic", help="A bag's PointCloud2 or Livox CustomMsg topic (default: its only one) [data.topic]"
    ),
    gt_poses: bool = typer.Option(
        None, "--gt-poses", help="Use the drive's ground-truth poses instead of KISS-ICP [data.gt_poses]"
    ),
    odometry: bool = typer.Option(
        False,
        "--odometry",
        help="Register with KISS-ICP where the drive brings poses it prefers (DynamicMap VIEWPOINTs) [data.gt_poses]",
    ),
    mesh_format: str | None = typer.Option(None, "--mesh-format", help="ply, obj or glb [outputs.mesh_format]"),
    save_static_scans: bool = typer.Option(
        None, "--save-static-scans", help="Write each scan's static points [outputs.save_static_scans]"
    ),
    allow_untrained: bool = typer.Option(
        None, "--allow-untrained", help="Run without trained weights (testing only) [mos.allow_untrained]"
    ),
    device: str | None = typer.Option(
        None, "--device", help="torch device of the network (cpu, cuda, ...) [mos.device]"
    ),
    threads: int | None = typer.Option(
        None, "--threads", min=1, help="torch and numba threads of each prediction (default 1) [mos.threads]"
    ),
    workers: int | None = typer.Option(
        None,
        "--workers",
        min=1,
        help="Scans predicted at once (default 2, at most 16; labels do not depend on it) [mos.workers]",
    ),
    overwrite: bool = typer.Option(False, "--overwrite", help="Replace an earlier run's outputs in OUT."),
    resume: bool = typer.Option(
        False, "--resume", help="Continue the run interrupted in OUT from its last checkpoint (same DATA and options)."
    ),
) -> None:
    """Clean a drive: KISS-ICP, Scan2Map MOS, volumetric belief, masked TSDF; meshes, labels and a report."""
    from pydantic import ValidationError

    from mapping.pipeline import validation_message
    from mosmap_common import DataError

    if odometry and gt_poses:
        fail("--gt-poses takes the drive's poses and --odometry KISS-ICP's: pass one", status=2)
    overrides = {
        "data.dataloader": dataloader,
        "data.sequence": sequence,
        "data.topic": topic,
        "data.first": jump,
        "data.n_scans": n_scans,
        "data.gt_poses": False if odometry else gt_poses,
        "mos.weights": weights,
        "mos.allow_untrained": allow_untrained,
        "mos.device": device,
        "mos.threads": threads,
        "mos.workers": workers,
        "outputs.baselines": baselines,
        "outputs.mesh_format": mesh_format,
        "outputs.save_static_scans": save_static_scans,
    }
    try:
        config = _pipeline_config(config_file, overrides, settings)
        metrics = _run_with_bar(data, out, config, overwrite, resume)
    except FileExistsError as error:
        fail(error, status=2)
    except ValidationError as error:
        fail(validation_message(error))
    except (DataError, ValueError, OSError) as error:
        fail(error)
    except KeyboardInterrupt:
        fail(_interrupted(out), status=130)
    typer.echo(_summary(out, metrics))


def _interrupted(out: Path) -> str:
    """What a Ctrl-C left in OUT, and how to go on."""
    from mapping.checkpoint import FILE, read_header

    if not (out / FILE).is_file():
        return f"interrupted before the first checkpoint: {out} holds nothing to resume; --overwrite starts again"
    header = read_header(out / FILE)
    return (
        f"interrupted: {out} holds a checkpoint after {header['done']} of {header['scans']} scans; --resume continues"
    )


@app.command(cls=Command)
def batch(
    drives: list[Path] = typer.Argument(
        ..., metavar="DRIVES", help="Drives (any input `mosmap run` takes), or .txt files listing them, one a line."
    ),
    out: Path = typer.Option(
        ..., "--out", "-o", help="Output folder: OUT/<drive name>/ as `mosmap run` writes it, and OUT/batch.json."
    ),
    config_file: str | None = typer.Option(
        None, "--config", metavar="FILE|PRESET", help="PipelineConfig YAML or preset for every drive."
    ),
    weights: Path | None = typer.Option(
        None, "--weights", help="mosmap MOS checkpoint (default: the shipped weights)."
    ),
    allow_untrained: bool = typer.Option(None, "--allow-untrained", help="Run without trained weights (testing only)."),
    address: str | None = typer.Option(
        None,
        "--address",
        help="Join this Ray cluster (auto: the one `ray start` runs on this node); default: a local Ray.",
    ),
    local_cpus: int | None = typer.Option(
        None, "--local-cpus", min=1, help="Cores the local Ray may use (default: all of them)."
    ),
    cpus_per_drive: int = typer.Option(
        1, "--cpus-per-drive", min=1, help="CPUs a drive's task takes: scans it predicts at once, odometry threads."
    ),
    retries: int = typer.Option(
        1, "--retries", min=0, help="Times a drive that failed (an error, a dead worker) is tried again."
    ),
) -> None:
    """Clean many drives with `mosmap run`'s pipeline, one Ray task a drive; a rerun skips the finished ones."""
    import importlib.util

    from mapping.batch import SUMMARY, list_drives, name_drives, run_batch

    if importlib.util.find_spec("ray") is None:
        fail("mosmap batch needs Ray: pip install 'mosmap[batch]'")
    if address is not None and local_cpus is not None:
        fail("--local-cpus is for a local Ray; with --address the cluster's nodes give their own cores", status=2)
    try:
        config = _pipeline_config(config_file, {"mos.weights": weights, "mos.allow_untrained": allow_untrained})
        jobs = name_drives(list_drives(drives))
        with _batch_display(len(jobs)) as show:
            rows = run_batch(jobs, out, config, address, local_cpus, cpus_per_drive, retries, on_update=show)
    except (ValueError, ConnectionError, OSError) as error:  # DataError is a ValueError
        fail(error)
    _print_batch_table(rows)
    failed = [row for row in rows if row["status"] == "failed"]
    if failed:
        fail(f"{len(failed)} of {len(rows)} drives failed; their errors are in {out / SUMMARY}")
    typer.echo(f"{len(rows)} drives finished; wrote {out / SUMMARY}")


SHOWN_RUNNING = 8


@contextlib.contextmanager
def _batch_display(total: int):
    """Yield `mapping.batch.run_batch`'s on_update drawing a bar across drives (done / running / failed,
    scans/s) and a line for each of the first SHOWN_RUNNING running drives."""
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    with Progress(
        TextColumn("[bold]{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TextColumn("{task.fields[info]}"),
        TimeElapsedColumn(),
    ) as bar:
        overall = bar.add_task("drives", total=total, info="")
        lines: dict[str, int] = {}

        def show(p) -> None:
            bar.update(
                overall,
                completed=p.done + p.skipped + p.failed,
                info=f"{p.done} done, {p.skipped} skipped, {len(p.running)} running, {p.queued} queued, "
                f"{p.failed} failed; {p.scans} scans, {p.scans_per_s:.2f} scans/s",
            )
            shown = dict(list(p.running.items())[:SHOWN_RUNNING])
            for name in set(lines) - set(shown):
                bar.remove_task(lines.pop(name))
            for name, r in shown.items():
                if name not in lines:
                    lines[name] = bar.add_task(f"  {name}", total=None, info="")
                info = f"attempt {r['attempt']} on {r['node']} (pid {r['pid']})"
                bar.update(lines[name], completed=r["done"], total=r["total"], info=info)

        yield show


WIDE_TABLE = 120


def _print_batch_table(rows: list[dict]) -> None:
    """Print `mosmap batch`'s table, a row a drive: status, tries, scans, Hz, wall and CPU seconds, peak memory
    (MB), error; on a console narrower than WIDE_TABLE columns the errors follow the table, a line each."""
    from rich import box
    from rich.console import Console
    from rich.table import Column, Table
    from rich.text import Text

    console = Console()
    inline = console.width >= WIDE_TABLE
    figures = [
        Column(name, justify="right", no_wrap=True) for name in ("tries", "scans", "Hz", "wall s", "CPU s", "MB")
    ]
    errors = [Column("error")] if inline else []
    table = Table(Column("drive", no_wrap=True), Column("status", no_wrap=True), *figures, *errors, box=box.SIMPLE_HEAD)

    for row in rows:
        table.add_row(
            Text(row["drive"]),
            row["status"],
            str(row["attempts"]),
            "-" if row["scans"] is None else str(row["scans"]),
            _number(row["hz"], 2),
            _number(row["wall_s"], 1),
            _number(row["cpu_s"], 1),
            _number(row["peak_memory_mb"], 0),
            *([Text(row["error"] or "")] if inline else []),
        )
    console.print(table)
    for row in [] if inline else [row for row in rows if row["error"]]:
        console.print(Text(f"{row['drive']}: {row['error']}"), soft_wrap=True)


def _number(value: float | None, digits: int = 1) -> str:
    """A figure for a table or summary line; "-" for None (a score without points to count, null in JSON)."""
    return "-" if value is None else f"{value:.{digits}f}"


def _summary(out: Path, metrics: dict) -> str:
    lines = [
        f"{metrics['scans']} scans ({len(metrics['skipped'])} skipped), {metrics['timings']['total']['hz']:.2f} Hz"
    ]
    for row, v in metrics["moving_object_segmentation"].items():
        scores = (_number(v[k]) for k in ("iou", "precision", "recall"))
        lines.append("  {}: moving IoU {} (precision {}, recall {})".format(row, *scores))
    return "\n".join([*lines, f"wrote {out} (report: {out / 'report.md'})"])


@app.command(cls=Command)
def demo(
    out: Path = typer.Option(Path("mosmap_demo"), "--out", "-o", help="Folder for the simulated drive and the run."),
    scans: int = typer.Option(100, "--scans", "-n", min=10, help="Scans to simulate."),
    seed: int = typer.Option(7, "--seed", min=0, help="Simulation seed."),
) -> None:
    """Simulate a 100-scan hdl64 drive with moving and parked cars, clean it with baselines, write the report."""
    from mapping.pipeline import PipelineConfig
    from mapping.simulation import simulate as run_simulation
    from mosmap_common import DataError

    drive = out / "drive"
    with _progress_bar() as bar:
        task = bar.add_task("simulate hdl64", total=scans, hz="")
        folder = run_simulation(
            drive, "hdl64", scans, seed, lambda done, _n: bar.update(task, completed=done), overwrite=True
        )
    config = PipelineConfig.model_validate({"outputs": {"baselines": True}})
    try:
        metrics = _run_with_bar(folder, out / "run", config, overwrite=True)
    except DataError as error:
        fail(error)
    typer.echo(_summary(out / "run", metrics))


@app.command("eval", cls=Command)
def evaluate(
    predictions: Path = typer.Argument(..., metavar="PRED", help="Folder of predicted .label files (251-259 moving)."),
    ground_truth: Path = typer.Argument(
        ..., metavar="GT", help="Folder of SemanticKITTI .label files, or a sequence folder with labels/."
    ),
    json_out: Path | None = typer.Option(None, "--json", help="Also write the scores as JSON."),
) -> None:
    """Moving IoU / precision / recall of predicted labels against SemanticKITTI labels (ignoring classes 0-1)."""

    from mapping.evaluation import score_label_folders
    from mosmap_common import DataError, write_json_atomic

    try:
        scores = score_label_folders(predictions, ground_truth)
    except DataError as error:
        fail(error)
    typer.echo(
        f"{scores['scans']} scans: moving IoU {scores['iou']:.2f}, precision {scores['precision']:.2f}, "
        f"recall {scores['recall']:.2f}, static points marked moving {scores['false_positive_rate']:.3f} % "
        f"({scores['tp']} TP, {scores['fp']} FP, {scores['fn']} FN)"
    )
    if scores["missing"]:
        typer.echo(
            f"warning: {len(scores['missing'])} ground-truth scans have no prediction: {scores['missing'][:5]}",
            err=True,
        )
    if json_out is not None:
        write_json_atomic(json_out, scores)


@app.command("convert-mapmos", cls=Command)
def convert_mapmos(
    mapmos_checkpoint: Path = typer.Argument(..., metavar="MAPMOS_CKPT", help="MapMOS Lightning checkpoint (.ckpt)"),
    output: Path = typer.Argument(..., metavar="OUT_PT", help="mosmap MOS checkpoint to write (.pt)"),
    max_range: float = typer.Option(
        50.0, "--max-range", min=0.1, help="Range crop in metres stored with the weights (MapMOS's default)."
    ),
    no_crop: bool = typer.Option(
        False, "--no-crop", help="Store no range crop (MapMOS's KITTI configs); overrides --max-range."
    ),
) -> None:
    """Convert MapMOS (MinkowskiEngine) weights into a mosmap checkpoint that runs on CPU or GPU."""
    from mos.checkpoint import CheckpointError, convert_mapmos_checkpoint
    from mos.config import MOSConfig

    try:
        written = convert_mapmos_checkpoint(
            mapmos_checkpoint, output, MOSConfig(max_range=None if no_crop else max_range)
        )
    except CheckpointError as exc:
        fail(exc)
    typer.echo(f"wrote {written}")


if __name__ == "__main__":
    app()
