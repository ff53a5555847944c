"""The `mosmap` command line. Commands import their heavy dependencies lazily to keep start-up fast.

Help is click's plain layout (typer's rich one prints a `<bool>` placeholder beside flags, which take no
value), and commands are `Command`s, whose usage lines name arguments as the README does (`OUT`).
Bad input ends in one line on stderr that names the file or the argument, and exit status 1 or 2.
"""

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


@app.command(cls=Command)
def version() -> None:
    """Print the installed mosmap version."""
    from importlib.metadata import version as dist_version

    typer.echo(dist_version("mosmap"))


SENSOR_NAMES = ("hdl64", "vlp32", "os1-128", "livox-mid40", "livox-avia")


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
) -> None:
    """Simulate a labelled drive through a procedural street scene with moving and parked agents."""
    from mapping.simulation.drive import check_arguments

    try:
        check_arguments(out, sensor, scans, seed, overwrite)
    except FileExistsError as error:
        fail(f"{error} (pass --overwrite to replace it)", status=2)
    except ValueError as error:
        fail(error, status=2)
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
        except OSError as error:
            fail(error)
    typer.echo(f"wrote {scans} scan{'' if scans == 1 else 's'} to {folder}")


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
