"""The `mosmap` command line. Commands import their heavy dependencies lazily to keep start-up fast."""

from pathlib import Path

import typer

app = typer.Typer(help="Turn recorded LiDAR drives into clean static maps and meshes.", no_args_is_help=True)


@app.callback()
def main() -> None:
    """mosmap: KISS-ICP registration, Scan2Map moving object segmentation, volumetric belief, TSDF meshes."""


@app.command()
def version() -> None:
    """Print the installed mosmap version."""
    from importlib.metadata import version as dist_version

    typer.echo(dist_version("mosmap"))


SENSOR_NAMES = ("hdl64", "vlp32", "os1-128", "livox-mid40", "livox-avia")


@app.command()
def simulate(
    out: Path = typer.Argument(..., help="SemanticKITTI root to write (OUT/sequences/00/...)."),
    sensor: str = typer.Option("hdl64", "--sensor", "-s", help=f"LiDAR model: {', '.join(SENSOR_NAMES)}."),
    scans: int = typer.Option(100, "--scans", "-n", help="Number of scans (sweeps) to simulate."),
    seed: int = typer.Option(0, "--seed", help="Random seed; the same seed gives the same bytes."),
    overwrite: bool = typer.Option(
        False,
        "--overwrite",
        help="Replace a sequence in OUT that simulate did not write (an earlier simulated drive is always replaced).",
    ),
) -> None:
    """Simulate a labelled drive through a procedural street scene with moving and parked agents."""
    if sensor not in SENSOR_NAMES:
        raise typer.BadParameter(
            f"unknown sensor {sensor!r}; choose one of {', '.join(SENSOR_NAMES)}", param_hint="--sensor"
        )
    if scans < 1:
        raise typer.BadParameter(f"must be at least 1, got {scans}", param_hint="--scans")
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

    from mapping.simulation import simulate as run_simulation

    with Progress(
        TextColumn("[bold]simulate[/] {task.description}"), BarColumn(), MofNCompleteColumn(), TimeRemainingColumn()
    ) as bar:
        task = bar.add_task(f"{sensor} seed {seed}", total=scans)
        try:
            folder = run_simulation(
                out,
                sensor,
                scans,
                seed,
                progress=lambda done, _total: bar.update(task, completed=done),
                overwrite=overwrite,
            )
        except FileExistsError as error:
            raise typer.BadParameter(f"{error} (pass --overwrite to replace it)", param_hint="OUT") from None
    typer.echo(f"wrote {scans} scans to {folder}")


@app.command("convert-mapmos")
def convert_mapmos(
    mapmos_checkpoint: Path = typer.Argument(..., help="MapMOS Lightning checkpoint (.ckpt)"),
    output: Path = typer.Argument(..., help="mosmap MOS checkpoint to write (.pt)"),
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
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(1) from exc
    typer.echo(f"wrote {written}")


if __name__ == "__main__":
    app()
