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


@app.command("convert-mapmos")
def convert_mapmos(
    mapmos_checkpoint: Path = typer.Argument(..., help="MapMOS Lightning checkpoint (.ckpt)"),
    output: Path = typer.Argument(..., help="mosmap MOS checkpoint to write (.pt)"),
) -> None:
    """Convert MapMOS (MinkowskiEngine) weights into a mosmap checkpoint that runs on CPU or GPU."""
    from mos.checkpoint import CheckpointError, convert_mapmos_checkpoint

    try:
        written = convert_mapmos_checkpoint(mapmos_checkpoint, output)
    except CheckpointError as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(1) from exc
    typer.echo(f"wrote {written}")


if __name__ == "__main__":
    app()
