"""The `cctnet` command line. Each command imports its heavy modules inside, so `cctnet --help` is instant."""

from __future__ import annotations

import typer

app = typer.Typer(help="CCTNet LiDAR place recognition: service, simulator, training, evaluation.",
                  no_args_is_help=True, add_completion=False)


@app.command()
def presets() -> None:
    """List the LiDAR presets (range-image geometries) the model knows."""
    from model.range_image import PRESETS

    for spec in PRESETS.values():
        typer.echo(f"{spec.name:8s} {spec.beams:4d}x{spec.width:<5d} fov +{spec.fov_up_deg}/-{spec.fov_down_deg} deg"
                   f"  max range {spec.max_range:g} m")


if __name__ == "__main__":
    app()
