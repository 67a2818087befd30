"""The `cctnet` command line. Each command imports its heavy modules inside, so `cctnet --help` is instant."""

from __future__ import annotations

import json
from pathlib import Path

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
        sensor: str = typer.Option(None, help="every sequence seen by this sensor's realistic model: "
                                              "HDL-64E, HDL-32E, VLP-16, OS1-64, OS1-128, OS0-64, OS0-128"),
        ) -> None:
    """Generate synthetic LiDAR sequences (KITTI layout plus sim_meta.json) from a simulator preset."""
    from sim.generate import generate_preset
    from sim.presets import PRESET_NAMES

    if preset not in PRESET_NAMES:
        raise typer.BadParameter(f"unknown preset {preset!r}; known: {', '.join(PRESET_NAMES)}",
                                 param_hint="--preset")
    from sim.sensor import DATASHEETS

    if sensor is not None and sensor not in DATASHEETS:
        raise typer.BadParameter(f"unknown sensor {sensor!r}; known: {', '.join(DATASHEETS)}",
                                 param_hint="--sensor")
    metas = generate_preset(preset, seed, out, show_progress=True, plots=plots, trajectory=trajectory,
                            density=density, sensor=sensor)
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
    """Run the web service (uvicorn) on the embedded SQLite store, or on PostgreSQL when
    CCTNET_DATABASE_URL is set (several replicas may share it)."""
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
    from service.app import create_app
    from service.server import serve

    serve(create_app(settings), settings)


@app.command("create-key")
def create_key(role: str = typer.Option(..., help="read, write or admin"),
               name: str = typer.Option("cli", help="a label for the key"),
               data_dir: str = typer.Option(None, help="store directory [CCTNET_DATA_DIR, ./data]")) -> None:
    """Create an API key in the store (CCTNET_DATABASE_URL's, else the data dir's) and print it once (only
    its hash is kept)."""
    from service.auth import ROLE_RANK, generate_key, hash_key
    from service.store.open import open_store

    if role not in ROLE_RANK:
        raise typer.BadParameter(f"role must be one of {', '.join(ROLE_RANK)}", param_hint="--role")
    settings = _service_settings(data_dir=data_dir)
    store = open_store(settings)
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
def replay(bag: str = typer.Argument(..., help="a ROS 1 .bag file or a ROS 2 bag directory (sqlite3, mcap)"),
           topic: str = typer.Option(..., help="the sensor_msgs/PointCloud2 topic, e.g. /points"),
           map_name: str = typer.Option(..., "--map", help="the map to localize in and add to (created "
                                        "when missing, with --sensor or --geometry)"),
           url: str = typer.Option("http://127.0.0.1:8000", help="the running service"),
           api_key: str = typer.Option(None, envvar="CCTNET_API_KEY", help="a write key [CCTNET_API_KEY]"),
           odom_topic: str = typer.Option(None, help="poses: nav_msgs/Odometry, geometry_msgs/PoseStamped "
                                          "or tf2_msgs/TFMessage (/tf); without it no trajectory is known"),
           every: int = typer.Option(1, min=1, help="send every N-th scan"),
           out: str = typer.Option("replay_out", help="directory for closures.csv, .g2o and .png"),
           session: str = typer.Option(None, help="session id of the scans [the bag's name]"),
           robot: str = typer.Option("", help="robot id of the scans"),
           tf_parent: str = typer.Option(None, help="/tf: the parent frame of the pose [any]"),
           tf_child: str = typer.Option(None, help="/tf: the child frame of the pose [the scans' frame]"),
           sensor: str = typer.Option(None, help="preset of a map created here [the model's own]"),
           geometry: str = typer.Option(None, help="geometry of a map created here, JSON (LidarGeometry)"),
           exclude_recent_s: float = typer.Option(None, min=0.0, help="no closures with the bag's own last "
                                                  "this many seconds [CCTNET_REPLAY_EXCLUDE_RECENT_S, 30]"),
           k: int = typer.Option(None, min=1, help="hits per scan [CCTNET_REPLAY_K, 5]"),
           ) -> None:
    """Drive a running service with a bag in loop-closure mode (localize with add) and write the loop
    closures it accepted as CSV, g2o pose graph (EDGE_SE2, VERTEX_SE2) and plot. Defaults of the
    tolerances and weights: CCTNET_REPLAY_* (service/config.py ReplaySettings); docs/replay.md."""
    from pathlib import Path

    from service.client import CCTNetError, Client, NotFound
    from service.config import ReplaySettings
    from service.replay import ReplayOptions, write_outputs
    from service.replay import replay as run_replay
    from service.ros.bags import BagError
    from service.ros.poses import TfFilter

    settings = ReplaySettings()
    given = {"exclude_recent_s": exclude_recent_s, "k": k}
    settings = settings.model_copy(update={n: v for n, v in given.items() if v is not None})
    options = ReplayOptions(bag=Path(bag), topic=topic, map_name=map_name, odom_topic=odom_topic, every=every,
                            session_id=session, robot_id=robot, tf=TfFilter(child=tf_child, parent=tf_parent))
    try:
        shape = json.loads(geometry) if geometry else None
    except json.JSONDecodeError as exc:
        raise typer.BadParameter(f"not JSON: {exc}", param_hint="--geometry") from exc
    try:
        with Client(url, api_key=api_key, timeout=settings.timeout_s) as client:
            try:
                client.get_map(map_name)
            except NotFound:
                client.create_map(map_name, sensor=sensor, geometry=shape,
                                  description=f"cctnet replay of {Path(bag).name}")
                typer.echo(f"created map {map_name!r}")
            result = run_replay(client, options, settings)
    except (BagError, CCTNetError) as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(1) from exc
    paths = write_outputs(result, Path(out), settings, title=f"{Path(bag).name}: "
                                                             f"{len(result.closures)} loop closures")
    rate = len(result.scans) / result.seconds if result.seconds > 0 else 0.0
    typer.echo(f"{len(result.scans)} scans sent in {result.seconds:.1f} s ({rate:.1f} scans/s), "
               f"{result.skipped_no_pose} without a pose within {settings.pose_tolerance_s} s and "
               f"{result.skipped_empty} empty ones skipped; "
               f"{len(result.closures)} loop closures accepted of {result.hits} hits")
    typer.echo(result.pose_note)
    typer.echo(f"wrote {paths['csv']}, {paths['g2o']}, {paths['plot']}")


@app.command()
def train(config: str = typer.Option(..., "--config", help="training config JSON (see configs/)"),
          steps: int = typer.Option(None, help="override the config's step count"),
          max_minutes: float = typer.Option(None, help="stop (resumably) after this many minutes"),
          device: str = typer.Option(None, help="auto, cpu or cuda [config]"),
          threads: int = typer.Option(None, help="torch CPU threads [config]"),
          set_: list[str] = typer.Option(None, "--set", help="KEY=VALUE config override, the value as JSON "  # noqa: B008
                                         "(model.rtm=false, name=run2); repeatable")) -> None:
    """Train CCTNet (or an ablation / baseline net); resumes from runs/<name>/last.pt when it exists."""
    from model.train import TrainConfig
    from model.train import train as run_training

    given = {"steps": steps, "max_minutes": max_minutes, "device": device, "threads": threads}
    overrides: dict[str, object] = {k: v for k, v in given.items() if v is not None}
    for item in set_ or []:
        key, sep, raw = item.partition("=")
        if not sep or not key:
            raise typer.BadParameter(f"--set {item!r}: expected KEY=VALUE")
        try:
            overrides[key] = json.loads(raw)
        except json.JSONDecodeError:
            overrides[key] = raw  # a bare string, e.g. name=run2
    result = run_training(TrainConfig.from_file(config, overrides))
    typer.echo(f"run {result.run_dir}: {result.steps} steps in {result.wall_seconds:.0f} s; "
               f"best validation {result.best}")


@app.command("eval")
def evaluate(split: str = typer.Option("datasets/test", help="dataset root (sequences/NN)"),
             checkpoint: list[str] = typer.Option(None, help="LABEL=PATH, repeatable [packaged]"),  # noqa: B008
             profile: list[str] = typer.Option(None, help="default, fast, thorough; repeatable"),  # noqa: B008
             set_: list[str] = typer.Option(None, "--set", help="KEY=VALUE config override, repeatable"),  # noqa: B008
             baselines: str = typer.Option("scan_context,fast_histogram", help="comma list, or 'none'"),
             out: str = typer.Option("results/eval", help="output directory"),
             exclusion: int = typer.Option(100, help="frames excluded before a query"),
             exclude_path_m: float = typer.Option(0.0, min=0.0, help="and metres of path before it"),
             criterion: str = typer.Option("overlap", help="overlap or distance"),
             overlap_threshold: float = typer.Option(0.3),
             distance_threshold: float = typer.Option(4.0),
             rotate_queries: bool = typer.Option(False, help="random query yaw"),
             lidar: str = typer.Option(None, help="data's preset, or its geometry as JSON (LidarSpec "
                                       "fields); another image size is resampled onto the model's "
                                       "[checkpoint's]"),
             cache: str = typer.Option("runs/cache", help="range-image and overlap cache"),
             device: str = typer.Option("cpu", help="cpu or cuda"),
             threads: int = typer.Option(0, help="torch threads (0 = default)"),
             backend: str = typer.Option("torch", help="torch or onnx"),
             closure_radius_m: float = typer.Option(None, min=0.0, help="also loop-closure metrics (true "
                                                    "within this many m; issue 41: 8)")) -> None:
    """Score recogniser profiles, CCTNet's descriptor and baselines on a split: Recall@1, Recall@1%, AR@N,
    F1max, yaw error; one row per profile; with --closure-radius-m the loop closures (recall at 100 %
    precision, F1max, false loops, relative pose error; model/evaluation/closures.py)."""
    from pathlib import Path

    import torch

    if threads > 0:
        torch.set_num_threads(threads)

    from model import PACKAGED_CHECKPOINT
    from model.evaluation import EvalConfig, check_baselines, run_evaluation
    from model.range_image import get_preset
    from model.recognition import DEFAULT_PROFILE, profile_config
    from model.recognition.config import parse_overrides
    from model.scan_cache import cache_sequence, find_sequences

    pairs = []
    for item in checkpoint or [f"CCTNet={PACKAGED_CHECKPOINT}"]:
        label, _, path = item.rpartition("=")
        pairs.append((label or Path(path).stem, Path(path)))
    profiles = tuple(p for p in (profile or [DEFAULT_PROFILE]) if p.lower() != "none")
    try:
        overrides = parse_overrides(set_ or [])
        for name in profiles:
            profile_config(name, overrides)
    except ValueError as exc:
        raise typer.BadParameter(str(exc), param_hint="--profile/--set") from exc
    from model.checkpoint import load_model

    model_spec = load_model(pairs[0][1]).spec
    if lidar is None:
        spec = model_spec
    elif lidar.lstrip().startswith("{"):
        import json

        from model.range_image import LidarSpec

        try:
            spec = LidarSpec.from_dict(json.loads(lidar))
        except (ValueError, TypeError, KeyError) as exc:
            raise typer.BadParameter(str(exc), param_hint="--lidar") from exc
    else:
        try:
            spec = get_preset(lidar)
        except KeyError as exc:
            raise typer.BadParameter(str(exc.args[0]), param_hint="--lidar") from exc
    # As the service keeps a map (service.maps.image_spec): scans of the model's image size are projected
    # with the sensor's geometry as given, others resampled onto the model's input (model.canonical).
    sensor = None if spec.shape == model_spec.shape else spec
    names = [b.strip() for b in baselines.split(",") if b.strip() and b.strip().lower() != "none"]
    try:
        check_baselines(names)  # before the ground truth, which can take minutes
    except (ValueError, ImportError) as exc:
        raise typer.BadParameter(str(exc), param_hint="--baselines") from exc
    config = EvalConfig(exclusion=exclusion, criterion=criterion, overlap_threshold=overlap_threshold,
                        distance_threshold=distance_threshold, rotate_queries=rotate_queries,
                        exclude_path_m=exclude_path_m)
    per_sequence = []
    for seq_dir in find_sequences(split):
        seq = cache_sequence(seq_dir, model_spec if sensor else spec, Path(cache), sensor=sensor)
        target = Path(out) / seq_dir.name
        results, info = run_evaluation(seq, config, pairs, names, target, Path(cache), device=device,
                                       backend=backend, profiles=profiles, overrides=overrides,
                                       closure_radius_m=closure_radius_m)
        per_sequence.append(results)
        typer.echo((target / "results.txt").read_text())
        typer.echo(f"wrote {target} (ground truth: {info['ground_truth_pairs']} pairs, "
                   f"{info['ground_truth_seconds']:.1f} s)")
    if len(per_sequence) > 1:
        _write_pooled(per_sequence, Path(out))


def _write_pooled(per_sequence: list, out: Path) -> None:
    """The pooled table of a split of several sequences: OUT/pooled.txt and OUT/pooled.json."""
    from model.evaluation.report import (
        direction_breakdown,
        format_directions,
        format_nearest_frames,
        format_pooled,
        nearest_frame_breakdown,
        pooled_rows,
    )

    rows = pooled_rows(per_sequence)
    directions = direction_breakdown(per_sequence)
    nearest = nearest_frame_breakdown(per_sequence)
    text = format_pooled(rows, f"all {len(per_sequence)} sequences, queries pooled")
    text += "\n\n" + format_directions(directions) + "\n\n" + format_nearest_frames(nearest)
    (out / "pooled.txt").write_text(text + "\n")
    (out / "pooled.json").write_text(json.dumps({"methods": rows, "directions": directions,
                                                 "nearest_frame": nearest}, indent=2))
    typer.echo(text)


if __name__ == "__main__":
    app()
