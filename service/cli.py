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
        typer.echo(f"{spec.name:8s} {spec.beams:4d}x{spec.width:<5d} "
                   f"fov +{spec.fov_up_deg}/-{spec.fov_down_deg} deg  max range {spec.max_range:g} m")


@app.command()
def sim(preset: str = typer.Option("demo", help="tiny, demo, train, train_sparse, val, val_city, test, "
                                                        "tiny_real, kitti_like, os0_like or "
                                                        "kitti_like_sparse"),
        seed: int = typer.Option(0, help="changes every random draw of the preset"),
        out: str = typer.Option(..., help="output root; writes OUT/sequences/NN/ in KITTI layout"),
        plots: bool = typer.Option(False, help="also write world_NN.png / frame_NN.png into OUT"),
        trajectory: str = typer.Option(None, help="KITTI sequence dir (poses.txt, calib.txt): build "
                                                  "the world along its poses, not the preset's route"),
        density: float = typer.Option(None, help="movable-object density for every sequence "
                                                 "(0 = static world; presets use 0.6-1.5)"),
        ) -> None:
    """Generate synthetic LiDAR sequences (KITTI layout plus sim_meta.json) from a simulator preset."""
    from sim.generate import generate_preset
    from sim.presets import PRESET_NAMES

    if preset not in PRESET_NAMES:
        raise typer.BadParameter(f"unknown preset {preset!r}; known: {', '.join(PRESET_NAMES)}",
                                 param_hint="--preset")
    metas = generate_preset(preset, seed, out, show_progress=True, plots=plots, trajectory=trajectory,
                            density=density)
    for meta in metas:
        s = meta["summary"]
        typer.echo(f"sequence {meta['sequence']}: {s['frames']} frames, {s['path_length_m']:.0f} m, "
                   f"revisits {s['revisit_share']:.0%} (reverse {s['reverse_revisit_share']:.0%})")


def _service_settings(**overrides: object):  # noqa: ANN202 - service.config.Settings, imported lazily
    from service.config import Settings

    return Settings(**{k: v for k, v in overrides.items() if v is not None})


@app.command()
def serve(host: str = typer.Option(None, help="bind address [CCTNET_HOST, 127.0.0.1]"),
          port: int = typer.Option(None, help="port [CCTNET_PORT, 8000]"),
          data_dir: str = typer.Option(None, help="store directory [CCTNET_DATA_DIR, ./data]"),
          model: str = typer.Option(None, help="checkpoint [CCTNET_MODEL_PATH, model/weights/cctnet.pt]"),
          no_auth: bool = typer.Option(False, "--no-auth",
                                       help="disable API keys (loopback hosts only)")) -> None:
    """Run the web service (uvicorn) on the embedded SQLite store."""
    settings = _service_settings(host=host, port=port, data_dir=data_dir, model_path=model,
                                 auth_enabled=False if no_auth else None)
    if not settings.model_path.is_file():
        typer.echo(f"error: model checkpoint not found: {settings.model_path}\n"
                   "  train one (cctnet train) or pass --model / CCTNET_MODEL_PATH", err=True)
        raise typer.Exit(2)
    try:
        settings.check()
    except ValueError as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(2) from exc
    import uvicorn

    from service.app import create_app

    uvicorn.run(create_app(settings), host=settings.host, port=settings.port, log_level="info")


@app.command("create-key")
def create_key(role: str = typer.Option(..., help="read, write or admin"),
               name: str = typer.Option("cli", help="a label for the key"),
               data_dir: str = typer.Option(None, help="store directory [CCTNET_DATA_DIR, ./data]")) -> None:
    """Create an API key in the store and print it once (only its hash is kept)."""
    from service.auth import ROLE_RANK, generate_key, hash_key
    from service.store.sqlite import SqliteMapStore

    if role not in ROLE_RANK:
        raise typer.BadParameter(f"role must be one of {', '.join(ROLE_RANK)}", param_hint="--role")
    settings = _service_settings(data_dir=data_dir)
    store = SqliteMapStore(settings.db_path)
    key = generate_key()
    store.add_api_key(name, role, hash_key(key))
    store.close()
    typer.echo(key)


@app.command()
def openapi(out: str = typer.Option("openapi/openapi.json", help="where to write the contract")) -> None:
    """Write the service's OpenAPI document (no model is loaded)."""
    from pathlib import Path

    from service.app import create_app
    from service.openapi import openapi_json

    Path(out).write_text(openapi_json(create_app(_service_settings(auth_enabled=True))))
    typer.echo(f"wrote {out}")


@app.command()
def demo(out: str = typer.Option("demo_out", help="directory for the plot and the simulated data"),
         model: str = typer.Option(None, help="checkpoint [model/weights/cctnet.pt]"),
         seed: int = typer.Option(0, help="simulator seed")) -> None:
    """Start the service on a temporary store, drive a simulated robot with revisits, report and plot."""
    from service.demo import run_demo

    run_demo(out_dir=out, model_path=model, seed=seed)


@app.command()
def train(config: str = typer.Option(..., "--config", help="training config JSON (see configs/)"),
          steps: int = typer.Option(None, help="override the config's step count"),
          max_minutes: float = typer.Option(None, help="stop (resumably) after this many minutes"),
          device: str = typer.Option(None, help="auto, cpu or cuda [config]"),
          threads: int = typer.Option(None, help="torch CPU threads [config]")) -> None:
    """Train CCTNet (or an ablation / baseline net); resumes from runs/<name>/last.pt when it exists."""
    from model.train import TrainConfig
    from model.train import train as run_training

    given = {"steps": steps, "max_minutes": max_minutes, "device": device, "threads": threads}
    overrides = {k: v for k, v in given.items() if v is not None}
    result = run_training(TrainConfig.from_file(config, overrides))
    typer.echo(f"run {result.run_dir}: {result.steps} steps in {result.wall_seconds:.0f} s; "
               f"best validation {result.best}")


@app.command("eval")
def evaluate(split: str = typer.Option("datasets/test", help="dataset root (sequences/NN) to evaluate on"),
             checkpoint: list[str] = typer.Option(None, help="LABEL=PATH or PATH; repeatable "  # noqa: B008
                                                  "[model/weights/cctnet.pt]"),
             baselines: str = typer.Option("scan_context,fast_histogram",
                                           help="comma list of scan_context, fast_histogram, m2dp, "
                                                "map_closures[:WINDOW frames, default 5], or 'none'; m2dp "
                                                "and map_closures need pip install -e '.[baselines]'"),
             out: str = typer.Option("results/eval", help="directory for the tables and plots"),
             exclusion: int = typer.Option(100, help="frames excluded before each query"),
             criterion: str = typer.Option("overlap", help="overlap (> threshold) or distance (<= 4 m)"),
             overlap_threshold: float = typer.Option(0.3),
             distance_threshold: float = typer.Option(4.0),
             rotate_queries: bool = typer.Option(False, help="roll each query by a random yaw"),
             lidar: str = typer.Option(None, help="LiDAR preset of the data [the checkpoint's, or HDL-64E]"),
             cache: str = typer.Option("runs/cache", help="range-image and overlap cache"),
             device: str = typer.Option("cpu", help="cpu or cuda"),
             threads: int = typer.Option(0, help="torch CPU threads (0 = torch's default)"),
             backend: str = typer.Option("torch", help="torch, or onnx (ONNX Runtime, as the service's "
                                                       "CCTNET_ENCODER_BACKEND)"),
             rerank: int = typer.Option(0, min=0, help="also score each checkpoint with its best N "
                                        "candidates re-ranked by range-image alignment (model/rerank.py; the "
                                        "service's CCTNET_RERANK_CANDIDATES); 0 = off"),
             ring_key: bool = typer.Option(False, "--ring-key", help="with --rerank, one more row per "
                                           "checkpoint: the alignment fused with Scan Context's ring-key "
                                           "distance (model.rerank.fused_score)"),
             lateral_offsets: str = typer.Option("0", help="with --rerank, one more row per checkpoint when "
                                                 "this lists more than 0: the last row with the query "
                                                 "also aligned as seen from these sideways offsets, comma-"
                                                 "separated metres (model.rerank.align_lateral; the "
                                                 "service's CCTNET_RERANK_LATERAL_OFFSETS_M)"),
             lateral_penalty: float = typer.Option(0.0, min=0.0, help="alignment score taken off per metre "
                                                   "of lateral offset"),
             ring_key_candidates: int = typer.Option(
                 0, min=0, help="with --rerank, one more row per checkpoint when > 0: the last row with "
                 "this many frames nearest by Scan Context ring key also re-ranked"),
             descriptor_weight: float = typer.Option(
                 0.0, min=0.0, help="with --rerank, one more row per checkpoint when > 0: the last row with "
                 "this weight times the descriptor similarity added to the fused score "
                 "(model.rerank.with_descriptor; the service's CCTNET_RERANK_DESCRIPTOR_WEIGHT)"),
             bev_weight: float = typer.Option(
                 0.0, min=0.0, help="with --rerank, one more row per checkpoint when > 0: the last row with "
                 "this weight times the bird's-eye-view registration score added (model/bev.py; the "
                 "service's CCTNET_RERANK_BEV_WEIGHT)"),
             place_separation: float = typer.Option(
                 0.0, min=0.0, help="with --rerank, one more row per checkpoint when > 0: the last row with "
                 "candidates within this many metres of a better one (database poses) moved after the "
                 "others (model.rerank.distinct_places; the service's CCTNET_MIN_SEPARATION_M)"),
             candidate_separation: float = typer.Option(
                 0.0, min=0.0, help="with --rerank, one more row per checkpoint when > 0: the last row with "
                 "the descriptor's candidates chosen as distinct places with this radius over its best 4 x "
                 "--rerank (the service's CCTNET_RERANK_CANDIDATE_SEPARATION_M)"),
             ring_key_separation: float = typer.Option(
                 0.0, min=0.0, help="with --rerank, one more row per checkpoint when > 0: the last row with "
                 "the ring-key candidates chosen as distinct places with this radius over the 4 x "
                 "--ring-key-candidates nearest by key (the service's CCTNET_RERANK_RING_KEY_SEPARATION_M)"),
             nearest_tolerance: float = typer.Option(
                 0.0, min=0.0, help="with --rerank and --bev-weight, one more row per checkpoint when > 0: "
                 "the last row with the top spot handed to the candidate nearest where the top hit's BEV "
                 "registration places the query, among those placing it within this many metres of there "
                 "(the service's CCTNET_RERANK_NEAREST_TOLERANCE_M)"),
             nearest_heading_tolerance: float = typer.Option(
                 None, min=0.0, max=180.0, help="with --nearest-tolerance: a candidate must also turn the "
                 "query to within this many degrees of the top hit's heading (the service's "
                 "CCTNET_RERANK_NEAREST_HEADING_TOLERANCE_DEG); unset = the placement alone"),
             verify_weight: float = typer.Option(
                 0.0, min=0.0, help="with --rerank and --bev-weight, one more row per checkpoint when > 0: "
                 "the last row with this weight times the verified overlap added (Over() of the raised "
                 "pixels under the BEV pose, model/verify.py; not in the service: docs/evaluation.md, "
                 "\"Session 21\")")
             ) -> None:
    """Evaluate checkpoints and baselines on a split: Recall@1, Recall@1%, AR@N, F1max, yaw error."""
    from pathlib import Path

    import torch

    if threads > 0:
        torch.set_num_threads(threads)

    from model.evaluate import EvalConfig, run_evaluation
    from model.range_image import get_preset
    from model.scan_cache import cache_sequence, find_sequences

    pairs = []
    for item in checkpoint or ["CCTNet=model/weights/cctnet.pt"]:
        label, _, path = item.rpartition("=")
        pairs.append((label or Path(path).stem, Path(path)))
    if lidar is None and pairs:
        from model.checkpoint import load_model

        spec = load_model(pairs[0][1]).spec
    else:
        spec = get_preset(lidar or "HDL-64E")
    from model.rerank import parse_lateral_offsets

    try:
        offsets = parse_lateral_offsets(lateral_offsets)
    except ValueError as exc:
        raise typer.BadParameter(str(exc), param_hint="--lateral-offsets") from exc
    if nearest_tolerance > 0 and not bev_weight:
        raise typer.BadParameter("needs --bev-weight > 0 (the BEV registration places the query)",
                                 param_hint="--nearest-tolerance")
    if verify_weight > 0 and not bev_weight:
        raise typer.BadParameter("needs --bev-weight > 0 (the BEV registration gives the pose)",
                                 param_hint="--verify-weight")
    names = [b.strip() for b in baselines.split(",") if b.strip() and b.strip().lower() != "none"]
    from model.evaluate import check_baselines

    try:
        check_baselines(names)  # before the ground truth, which can take minutes
    except (ValueError, ImportError) as exc:
        raise typer.BadParameter(str(exc), param_hint="--baselines") from exc
    config = EvalConfig(exclusion=exclusion, criterion=criterion, overlap_threshold=overlap_threshold,
                        distance_threshold=distance_threshold, rotate_queries=rotate_queries)
    for seq_dir in find_sequences(split):
        seq = cache_sequence(seq_dir, spec, Path(cache))
        target = Path(out) / seq_dir.name
        _, info = run_evaluation(seq, config, pairs, names, target, Path(cache), device=device,
                                 backend=backend, rerank=rerank, ring_key=ring_key,
                                 lateral_offsets_m=offsets, lateral_penalty=lateral_penalty,
                                 ring_key_candidates=ring_key_candidates,
                                 descriptor_weight=descriptor_weight, bev_weight=bev_weight,
                                 place_separation_m=place_separation,
                                 candidate_separation_m=candidate_separation,
                                 ring_key_separation_m=ring_key_separation,
                                 nearest_tolerance_m=nearest_tolerance,
                                 nearest_heading_tolerance_deg=nearest_heading_tolerance,
                                 verify_weight=verify_weight)
        typer.echo((target / "results.txt").read_text())
        typer.echo(f"wrote {target} (ground truth: {info['ground_truth_pairs']} pairs, "
                   f"{info['ground_truth_seconds']:.1f} s)")


if __name__ == "__main__":
    app()
