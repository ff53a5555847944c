"""The `mosmap` command line. Commands import their heavy dependencies lazily to keep start-up fast."""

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


if __name__ == "__main__":
    app()
