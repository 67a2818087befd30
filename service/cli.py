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


@app.command()
def sim(preset: str = typer.Option("demo", help="tiny, demo, train, val or test"),
        seed: int = typer.Option(0, help="changes every random draw of the preset"),
        out: str = typer.Option(..., help="output root; writes OUT/sequences/NN/ in KITTI layout"),
        plots: bool = typer.Option(False, help="also write world_NN.png / frame_NN.png into OUT")) -> None:
    """Generate synthetic LiDAR sequences (KITTI layout plus sim_meta.json) from a simulator preset."""
    from sim.generate import generate_preset
    from sim.presets import PRESET_NAMES

    if preset not in PRESET_NAMES:
        raise typer.BadParameter(f"unknown preset {preset!r}; known: {', '.join(PRESET_NAMES)}",
                                 param_hint="--preset")
    metas = generate_preset(preset, seed, out, show_progress=True, plots=plots)
    for meta in metas:
        s = meta["summary"]
        typer.echo(f"sequence {meta['sequence']}: {s['frames']} frames, {s['path_length_m']:.0f} m, "
                   f"revisits {s['revisit_share']:.0%} (reverse {s['reverse_revisit_share']:.0%})")


if __name__ == "__main__":
    app()
