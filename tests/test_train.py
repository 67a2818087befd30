"""Training on the tiny simulator preset: the loss goes down, runs resume exactly, configs are checked."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
import pytest
import torch

from model.checkpoint import load_model
from model.train import TrainConfig, train

# A small image geometry (HDL-64E field of view, 16 x 120 pixels) and a tiny net keep each step ~10 ms.
SMALL_LIDAR = {"name": "small", "beams": 16, "width": 120, "fov_up_deg": 3.0, "fov_down_deg": 25.0,
               "max_range": 80.0}
TINY_MODEL = {"ccm_channels": [4, 4, 8, 8, 8, 8, 8, 8, 8], "d_model": 16, "heads": 2, "ffn_dim": 32,
              "netvlad_clusters": 8, "descriptor_dim": 16}


@pytest.fixture(scope="module")
def tiny_data(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from sim.generate import generate_preset

    out = tmp_path_factory.mktemp("tiny")
    generate_preset("tiny", 0, out, show_progress=False)
    return out


def config(tiny_data: Path, tmp_path: Path, **kw: object) -> TrainConfig:
    base = {"name": "t", "train": [str(tiny_data)], "val": "", "lidar": SMALL_LIDAR, "model": TINY_MODEL,
            "steps": 60, "val_every": 0, "revisit_gap": 10, "runs_dir": str(tmp_path / "runs"),
            "cache_dir": str(tmp_path / "cache"), "checkpoint_every": 10, "progress": False, "threads": 1,
            "pair_max_distance": 60.0}
    base.update(kw)
    return TrainConfig.from_dict(base)


def read_losses(run_dir: Path) -> list[float]:
    with (run_dir / "log.csv").open() as fh:
        return [float(r["loss"]) for r in csv.DictReader(fh)]


def test_tiny_run_lowers_the_loss_and_writes_its_outputs(tiny_data: Path, tmp_path: Path) -> None:
    result = train(config(tiny_data, tmp_path, val=str(tiny_data), val_every=30, val_exclusion=10,
                          snapshot_steps=[30]))
    losses = read_losses(result.run_dir)
    assert len(losses) == 60
    assert np.mean(losses[-15:]) < 0.8 * np.mean(losses[:15])
    assert 0.0 <= result.best["val_recall_at_1"] <= 1.0 and result.best["step"] in (30, 60)
    for name in ("config.json", "log.csv", "loss.png", "last.pt", "best.pt", "best_step30.pt", "val.json"):
        assert (result.run_dir / name).exists(), name
    resolved = json.loads((result.run_dir / "config.json").read_text())
    assert resolved["lidar"] == SMALL_LIDAR and resolved["batch"] == 6 and resolved["lr"] == 1e-3


    model = load_model(result.run_dir / "best.pt")
    assert model.spec.shape == (16, 120)
    assert model.meta["steps"] == 60 and model.meta["seed"] == 0


def test_resumed_run_matches_an_uninterrupted_one(tiny_data: Path, tmp_path: Path) -> None:
    straight = train(config(tiny_data, tmp_path / "a", steps=20))
    train(config(tiny_data, tmp_path / "b", steps=12))
    resumed = train(config(tiny_data, tmp_path / "b", steps=20))
    assert resumed.steps == 20
    assert read_losses(resumed.run_dir) == pytest.approx(read_losses(straight.run_dir), rel=1e-4)
    a = torch.load(straight.run_dir / "last.pt", weights_only=False)["net"]
    b = torch.load(resumed.run_dir / "last.pt", weights_only=False)["net"]
    for key in a:
        torch.testing.assert_close(a[key], b[key], rtol=1e-4, atol=1e-5)


def test_triplet_loss_runs(tiny_data: Path, tmp_path: Path) -> None:
    zero_padding = {**TINY_MODEL, "circular": False}
    result = train(config(tiny_data, tmp_path, steps=5, loss="triplet", model=zero_padding))
    assert all(np.isfinite(read_losses(result.run_dir)))


def test_batch_all_triplet_run_trains(tiny_data: Path, tmp_path: Path) -> None:
    result = train(config(tiny_data, tmp_path, steps=5, loss="triplet_all", pairs="all"))
    assert len(read_losses(result.run_dir)) == 5 and all(np.isfinite(read_losses(result.run_dir)))


def test_all_pairs_cosine_run_lowers_the_loss(tiny_data: Path, tmp_path: Path) -> None:
    result = train(config(tiny_data, tmp_path, steps=40, loss="overlap_cosine", pairs="all"))
    losses = read_losses(result.run_dir)
    assert np.mean(losses[-10:]) < 0.8 * np.mean(losses[:10])


def test_listwise_run_trains(tiny_data: Path, tmp_path: Path) -> None:
    result = train(config(tiny_data, tmp_path, steps=10, loss="overlap_listwise", pairs="all"))
    assert len(read_losses(result.run_dir)) == 10 and all(np.isfinite(read_losses(result.run_dir)))


def test_listwise_loss_fits_one_batch(tiny_data: Path, tmp_path: Path) -> None:
    """On one fixed batch the listwise term's gradient steps lower it (its floor is the target's entropy,
    which changes from batch to batch, so a run's logged loss is too noisy to show this in a few steps)."""
    import torch

    from model.cctnet import CCTNetConfig, build_model, prepare_input
    from model.losses import overlap_listwise_loss
    from model.scan_cache import cache_sequence, find_sequences
    from model.train import BatchSampler, prepare_sequence, resolve_spec

    cfg = config(tiny_data, tmp_path, loss="overlap_listwise", pairs="all")
    spec = resolve_spec(cfg.lidar)
    seq = cache_sequence(find_sequences(str(tiny_data))[0], spec, Path(cfg.cache_dir), progress=False)
    sampler = BatchSampler([prepare_sequence(seq, cfg, False)], cfg, np.random.default_rng(0))
    q, r, _, full = sampler.sample()
    torch.manual_seed(0)
    net = build_model(CCTNetConfig(height=spec.beams, width=spec.width, **TINY_MODEL))
    opt = torch.optim.Adam(net.parameters(), lr=1e-3)
    x, target = prepare_input(np.concatenate([q, r])), torch.from_numpy(full)
    losses = []
    for _ in range(30):
        d = net(x)
        loss = overlap_listwise_loss(d, d, target, exclude_diagonal=True)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    assert losses[-1] < 0.9 * losses[0]


def test_config_rejects_unknown_keys_and_bad_values(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="unknown training config keys"):
        TrainConfig.from_dict({"stepz": 3})
    with pytest.raises(ValueError, match="loss must be"):
        TrainConfig(loss="l2")
    with pytest.raises(ValueError, match="pairs must be"):
        TrainConfig(pairs="some")
    with pytest.raises(ValueError, match="mix"):
        TrainConfig(mix=(0.0, 0.0, 0.0))
    path = tmp_path / "c.json"
    path.write_text(json.dumps({"name": "x", "steps": 7}))
    assert TrainConfig.from_file(path, {"steps": 9}).steps == 9


def test_overrides_set_fields_and_fields_of_the_model_block(tmp_path) -> None:
    """The Table 5 rows are the baseline config with overrides (docs/evaluation.md): a dotted key changes
    one field of a dict field and keeps the others."""
    path = tmp_path / "c.json"
    path.write_text(json.dumps({"name": "x", "model": {"circular": False, "rtm": False, "d_model": 32}}))
    config = TrainConfig.from_file(path, {"name": "y", "model.circular": True, "loss": "overlap_cosine"})
    assert config.name == "y" and config.loss == "overlap_cosine"
    assert config.model == {"circular": True, "rtm": False, "d_model": 32}
    with pytest.raises(ValueError, match="not a dict field"):
        TrainConfig.from_file(path, {"name.part": 1})


def test_train_command_parses_set_values_as_json(tmp_path, monkeypatch) -> None:
    from typer.testing import CliRunner

    import model.train
    from service.cli import app

    seen = {}
    monkeypatch.setattr(model.train, "train", lambda cfg: seen.setdefault("config", cfg) and None)
    path = tmp_path / "c.json"
    path.write_text(json.dumps({"name": "x", "model": {"rtm": False}}))
    result = CliRunner().invoke(app, ["train", "--config", str(path), "--set", "model.rtm=true",
                                      "--set", "name=run2", "--set", "steps=5"])
    config = seen["config"]
    assert config.model == {"rtm": True} and config.name == "run2" and config.steps == 5, result.output
    bad = CliRunner().invoke(app, ["train", "--config", str(path), "--set", "steps"])
    assert bad.exit_code != 0


def test_shipped_configs_parse() -> None:
    for path in sorted(Path("configs").glob("*.json")):
        TrainConfig.from_file(path)


def test_ship_checkpoint_keeps_fp16_only_within_cosine(tmp_path: Path) -> None:
    from model.cctnet import CCTNetConfig, build_model
    from model.checkpoint import save_checkpoint
    from model.range_image import LidarSpec
    from model.train import ship_checkpoint

    spec = LidarSpec.from_dict(SMALL_LIDAR)
    torch.manual_seed(0)
    net = build_model(CCTNetConfig(height=16, width=120, **TINY_MODEL))
    source = tmp_path / "best.pt"
    save_checkpoint(source, net, spec, {"name": "cctnet", "steps": 3})
    images = np.random.default_rng(0).uniform(1, 60, (4, 16, 120)).astype(np.float32)
    info = ship_checkpoint(source, tmp_path / "shipped.pt", {"test_metrics": {"recall_at_1": 0.5}}, images)
    assert info["half"] and info["min_cosine"] >= 0.999
    assert info["bytes"] < source.stat().st_size
    shipped = load_model(tmp_path / "shipped.pt")
    assert shipped.meta["steps"] == 3 and shipped.meta["test_metrics"] == {"recall_at_1": 0.5}


def test_init_from_starts_with_the_given_weights(tiny_data: Path, tmp_path: Path) -> None:
    first = train(config(tiny_data, tmp_path / "a", steps=5))
    source = torch.load(first.run_dir / "best.pt", weights_only=True)["state_dict"]
    start = str(first.run_dir / "best.pt")
    tuned = train(config(tiny_data, tmp_path / "b", steps=1, lr=1e-12, init_from=start))
    after = torch.load(tuned.run_dir / "last.pt", weights_only=False)["net"]
    for key, value in source.items():
        if value.is_floating_point() and "running" not in key:
            torch.testing.assert_close(after[key], value, rtol=1e-5, atol=1e-6)
    with pytest.raises(ValueError, match="model config differs"):
        train(config(tiny_data, tmp_path / "c", steps=1, init_from=str(first.run_dir / "best.pt"),
                     model={**TINY_MODEL, "d_model": 8}))
    # a run may add the position bias to a model without it: same weights, a zero table, its own rate
    biased = train(config(tiny_data, tmp_path / "d", steps=1, lr=1e-12, init_from=start,
                          model={**TINY_MODEL, "relative_position_bias": True}, position_bias_lr_factor=7.0))
    state = torch.load(biased.run_dir / "last.pt", weights_only=False)
    for key, value in source.items():
        if value.is_floating_point() and "running" not in key:
            torch.testing.assert_close(state["net"][key], value, rtol=1e-5, atol=1e-6)
    assert state["net"]["rtm.position_bias.table"].abs().max().item() < 1e-9
    assert [g["lr_factor"] for g in state["optimiser"]["param_groups"]] == [1.0, 7.0]
    # ... or the azimuth spectrum (no weights): the same weights, the run's config keeps the spectrum
    spectral = train(config(tiny_data, tmp_path / "e", steps=1, lr=1e-12, init_from=start,
                            model={**TINY_MODEL, "azimuth_spectrum_bins": 2, "azimuth_spectrum_weight": 3.0}))
    state = torch.load(spectral.run_dir / "last.pt", weights_only=False)
    for key, value in source.items():
        if value.is_floating_point() and "running" not in key:
            torch.testing.assert_close(state["net"][key], value, rtol=1e-5, atol=1e-6)
    assert load_model(spectral.run_dir / "best.pt").config.azimuth_spectrum_bins == 2


def test_grouped_sampler_pairs_queries_at_one_place() -> None:
    from model.range_image import LidarSpec
    from model.scan_cache import CachedSequence
    from model.train import BatchSampler, TrainingSequence

    n = 12
    spec = LidarSpec.from_dict(SMALL_LIDAR)
    seq = CachedSequence("s", np.ones((n, 16, 120), dtype=np.float16), np.stack([np.eye(4)] * n), spec)
    overlap = np.eye(n, dtype=np.float32)
    for k in range(0, n, 2):  # frames 2k and 2k+1 are the same place
        overlap[k, k + 1] = overlap[k + 1, k] = 0.8
    high = [np.array([i ^ 1]) for i in range(n)]
    empty = [np.zeros(0, dtype=np.int64)] * n
    ts = TrainingSequence(seq, np.arange(n), overlap, high, empty, high, empty)
    cfg = TrainConfig(group_size=2, mix=(1.0, 0.0, 0.0), augment_roll=False)
    sampler = BatchSampler([ts], cfg, np.random.default_rng(0))
    for _ in range(5):
        q, r, ov, full = sampler.sample()
        assert q.shape == r.shape == (6, 16, 120) and ov.shape == (6, 6) and full.shape == (12, 12)
        np.testing.assert_array_equal(full[:6, 6:], ov)  # the query x reference block is the same labels
        np.testing.assert_array_equal(np.diag(full), np.ones(12))
        np.testing.assert_array_equal(full, full.T)
        # Each place gives two queries and each query a high partner: a 2x2 block of positives per place.
        assert np.count_nonzero(ov >= 0.8) >= 12


def test_hard_negatives_are_the_most_similar_low_overlap_frames() -> None:
    from model.range_image import LidarSpec
    from model.scan_cache import CachedSequence
    from model.train import POSITIVE_OVERLAP, BatchSampler, TrainingSequence

    n = 8
    spec = LidarSpec.from_dict(SMALL_LIDAR)
    seq = CachedSequence("s", np.ones((n, 16, 120), dtype=np.float16), np.stack([np.eye(4)] * n), spec)
    overlap = np.eye(n, dtype=np.float32)
    overlap[0, 1] = overlap[1, 0] = 0.9  # frame 1 is the same place as frame 0: never a negative of it
    bank = np.zeros((n, 4), dtype=np.float32)
    bank[:, 0] = [1.0, 0.99, 0.1, 0.95, 0.2, 0.3, 0.9, 0.0]  # similar to frame 0: 1, 3, 6 (in that order)
    bank[:, 1] = np.sqrt(1.0 - bank[:, 0] ** 2)
    empty = [np.zeros(0, dtype=np.int64)] * n
    ts = TrainingSequence(seq, np.arange(n), overlap, empty, empty, empty, empty, bank=bank)
    cfg = TrainConfig(hard_share=1.0, hard_pool=2, augment_roll=False)
    sampler = BatchSampler([ts], cfg, np.random.default_rng(0))
    picks = {sampler._partner(ts, 0) for _ in range(50)}
    assert picks == {3, 6}, picks  # the two most similar frames whose overlap is below the threshold
    assert overlap[0, 3] < POSITIVE_OVERLAP
    q, r, _, _ = sampler.sample()
    sampler.update_bank(np.full((12, 4), 0.5, dtype=np.float32))
    assert np.all(ts.bank[sampler.last[1]] == 0.5)


def test_hard_negative_run_resumes_exactly(tiny_data: Path, tmp_path: Path) -> None:
    hard = {"loss": "overlap_cosine", "hard_share": 0.5, "hard_refresh_every": 7, "checkpoint_every": 5}
    straight = train(config(tiny_data, tmp_path / "a", steps=16, **hard))
    train(config(tiny_data, tmp_path / "b", steps=10, **hard))
    resumed = train(config(tiny_data, tmp_path / "b", steps=16, **hard))
    assert read_losses(resumed.run_dir) == pytest.approx(read_losses(straight.run_dir), rel=1e-4)


def test_cosine_schedule_runs_from_lr_to_lr_min() -> None:
    from model.train import learning_rate

    cfg = TrainConfig(steps=100, lr=1e-3, lr_schedule="cosine", lr_min=1e-5)
    assert learning_rate(cfg, 0) == pytest.approx(1e-3)
    assert learning_rate(cfg, 50) == pytest.approx(0.5 * (1e-3 + 1e-5))
    assert learning_rate(cfg, 100) == pytest.approx(1e-5)
    assert learning_rate(TrainConfig(lr=3e-4), 77) == 3e-4
    with pytest.raises(ValueError, match="lr_schedule"):
        TrainConfig(lr_schedule="step")
    with pytest.raises(ValueError, match="lr_min"):
        TrainConfig(lr=1e-4, lr_schedule="cosine", lr_min=1e-3)
    assert TrainConfig(lr=1e-6).lr_min > 1e-6  # a constant schedule ignores lr_min


def test_update_ema_is_the_exact_running_average() -> None:
    from model.train import update_ema

    torch.manual_seed(0)
    net = torch.nn.Sequential(torch.nn.Linear(3, 4), torch.nn.BatchNorm1d(4))
    ema = torch.nn.Sequential(torch.nn.Linear(3, 4), torch.nn.BatchNorm1d(4))
    net(torch.randn(8, 3))  # moves the running statistics and the batch counter
    before = {k: v.clone() for k, v in ema.state_dict().items()}
    update_ema(ema, net, 0.75)
    for key, value in ema.state_dict().items():
        theirs = net.state_dict()[key]
        if value.is_floating_point():
            torch.testing.assert_close(value, 0.75 * before[key] + 0.25 * theirs)
        else:
            assert torch.equal(value, theirs), key
    assert not torch.equal(ema.state_dict()["0.weight"], net.state_dict()["0.weight"])


def test_ema_run_ships_the_average_and_resumes_exactly(tiny_data: Path, tmp_path: Path) -> None:
    ema = {"ema_decay": 0.8, "checkpoint_every": 5}
    straight = train(config(tiny_data, tmp_path / "a", steps=16, **ema))
    train(config(tiny_data, tmp_path / "b", steps=10, **ema))
    resumed = train(config(tiny_data, tmp_path / "b", steps=16, **ema))
    assert read_losses(resumed.run_dir) == pytest.approx(read_losses(straight.run_dir), rel=1e-4)
    state = torch.load(straight.run_dir / "last.pt", weights_only=False)
    resumed_state = torch.load(resumed.run_dir / "last.pt", weights_only=False)
    shipped = torch.load(straight.run_dir / "best.pt", weights_only=True)["state_dict"]
    key = next(k for k, v in state["net"].items() if v.is_floating_point() and "running" not in k)
    for name, value in state["ema"].items():
        torch.testing.assert_close(resumed_state["ema"][name], value, rtol=1e-4, atol=1e-5)
        torch.testing.assert_close(shipped[name].float(), value.float(), rtol=1e-5, atol=1e-6)
    assert not torch.allclose(state["ema"][key], state["net"][key])
    train(config(tiny_data, tmp_path / "c", steps=4))
    written = (tmp_path / "c" / "runs" / "t" / "config.json").read_text()
    with pytest.raises(ValueError, match="ema_decay 0.0"):
        train(config(tiny_data, tmp_path / "c", steps=8, ema_decay=0.8))
    assert (tmp_path / "c" / "runs" / "t" / "config.json").read_text() == written  # refused before writing
    with pytest.raises(ValueError, match="ema_decay 0.8"):  # an EMA run resumed without it, or with another
        train(config(tiny_data, tmp_path / "b", steps=20))
    with pytest.raises(ValueError, match="ema_decay 0.8"):
        train(config(tiny_data, tmp_path / "b", steps=20, ema_decay=0.9))
    old_format = torch.load(resumed.run_dir / "last.pt", weights_only=False)
    del old_format["ema_decay"]  # state files written before the value was recorded
    torch.save(old_format, resumed.run_dir / "last.pt")
    with pytest.raises(ValueError, match="unrecorded"):
        train(config(tiny_data, tmp_path / "b", steps=20))
    with pytest.raises(ValueError, match="ema_decay"):
        config(tiny_data, tmp_path, ema_decay=1.0)


def test_validation_scores_the_average_not_the_raw_weights(tiny_data: Path, tmp_path: Path,
                                                           monkeypatch: pytest.MonkeyPatch) -> None:
    import model.train as train_module

    scored: list[dict[str, torch.Tensor]] = []
    real_validate = train_module.validate

    def recording_validate(encoder, val, cfg):  # type: ignore[no-untyped-def]
        scored.append({k: v.clone() for k, v in encoder.net.state_dict().items()})
        return real_validate(encoder, val, cfg)

    monkeypatch.setattr(train_module, "validate", recording_validate)
    run = train(config(tiny_data, tmp_path, steps=6, val=str(tiny_data), val_every=6, val_exclusion=10,
                       ema_decay=0.8))
    state = torch.load(run.run_dir / "last.pt", weights_only=False)
    assert len(scored) == 1
    for name, value in state["ema"].items():
        assert torch.equal(scored[0][name], value), name
    key = next(k for k, v in state["net"].items() if v.is_floating_point() and "running" not in k)
    assert not torch.allclose(scored[0][key], state["net"][key])


AUGMENT_ALL = {"row_dropout": 0.1, "translate_m": 1.0, "occlusion_share": 0.5, "range_noise_m": 0.02,
               "sensor_share": 0.5}


def test_augmentations_off_leave_batches_as_rolled_cached_frames(tiny_data: Path, tmp_path: Path) -> None:
    from model.scan_cache import cache_sequence, find_sequences
    from model.train import BatchSampler, prepare_sequence, resolve_spec

    cfg = config(tiny_data, tmp_path)
    assert not cfg.augment_config().active
    spec = resolve_spec(cfg.lidar)
    seq = cache_sequence(find_sequences(str(tiny_data))[0], spec, Path(cfg.cache_dir), progress=False)
    ts = prepare_sequence(seq, cfg, False)
    sampler = BatchSampler([ts], cfg, np.random.default_rng(0))
    for _ in range(3):
        q, r, _, _ = sampler.sample()
        _, both, xy = sampler.last
        np.testing.assert_allclose(xy, seq.poses[ts.frames[both], :2, 3])  # not translated: the poses
        for img, i in zip(np.concatenate([q, r]), both, strict=True):
            frame = np.asarray(seq.ranges[ts.frames[i]], dtype=np.float32)
            assert any(np.array_equal(img, np.roll(frame, s, axis=1)) for s in range(spec.width))


def test_augmented_run_is_finite_and_resumes_exactly(tiny_data: Path, tmp_path: Path) -> None:
    straight = train(config(tiny_data, tmp_path / "a", steps=8, **AUGMENT_ALL))
    train(config(tiny_data, tmp_path / "b", steps=5, **AUGMENT_ALL))
    resumed = train(config(tiny_data, tmp_path / "b", steps=8, **AUGMENT_ALL))
    losses = read_losses(resumed.run_dir)
    assert len(losses) == 8 and all(np.isfinite(losses))
    assert losses == pytest.approx(read_losses(straight.run_dir), rel=1e-4)


def test_config_refuses_bad_augmentations(tmp_path: Path) -> None:
    with pytest.raises(KeyError, match="HDL-128"):
        TrainConfig.from_dict({"sensor_share": 0.5, "sensors": ["HDL-128"]})
    with pytest.raises(ValueError, match="row_dropout"):
        TrainConfig.from_dict({"row_dropout": 2.0})


def test_distance_weight_is_one_at_a_place_and_zero_beyond_the_radius() -> None:
    from model.train import distance_weight

    poses = np.tile(np.eye(4), (4, 1, 1))
    poses[:, :3, 3] = [[0, 0, 0], [3, 4, 0], [0, 10, 0], [0, 0, 30]]  # 5 m, 10 m and straight above
    w = distance_weight(poses, 10.0)
    np.testing.assert_allclose(w, w.T)
    np.testing.assert_allclose(np.diag(w), 1.0)
    assert w[0, 1] == pytest.approx(0.5) and w[0, 2] == 0.0
    assert w[1, 2] == pytest.approx(1 - np.hypot(3, 6) / 10)
    assert w[0, 3] == 1.0  # planar: height does not separate two places


def test_sharpened_target_is_over_times_the_distance_weight(tiny_data: Path, tmp_path: Path) -> None:
    from model.scan_cache import cache_sequence, find_sequences
    from model.train import distance_weight, prepare_sequence, resolve_spec

    plain_cfg = config(tiny_data, tmp_path)
    sharp_cfg = config(tiny_data, tmp_path, target_radius_m=8.0)
    seq = cache_sequence(find_sequences(str(tiny_data))[0], resolve_spec(plain_cfg.lidar),
                         Path(plain_cfg.cache_dir), progress=False)
    plain, sharp = prepare_sequence(seq, plain_cfg, False), prepare_sequence(seq, sharp_cfg, False)
    weight = distance_weight(seq.poses[sharp.frames], 8.0)
    np.testing.assert_allclose(sharp.overlap, plain.overlap * weight, rtol=1e-6)
    xy = seq.poses[sharp.frames, :2, 3]
    far = np.linalg.norm(xy[:, None] - xy[None], axis=-1) >= 8.0
    assert (plain.overlap[far] > 0.3).any()  # Over() alone links frames 8 m or more apart ...
    assert not sharp.overlap[far].any()  # ... the sharpened target does not
    assert all(not far[i, sharp.high[i]].any() and not far[i, sharp.mid[i]].any() for i in range(len(far)))


def test_validation_counts_matches_by_the_chosen_criterion(tiny_data: Path, tmp_path: Path) -> None:
    from model.scan_cache import cache_sequence, find_sequences
    from model.train import resolve_spec, validate

    with pytest.raises(ValueError, match="val_criterion"):
        TrainConfig(val_criterion="nearby")
    with pytest.raises(ValueError, match="target_radius_m"):
        TrainConfig(target_radius_m=-1.0)
    run = train(config(tiny_data, tmp_path, steps=2))
    model = load_model(run.run_dir / "best.pt")
    spec = resolve_spec(SMALL_LIDAR)
    seq = cache_sequence(find_sequences(str(tiny_data))[0], spec, tmp_path / "cache", progress=False)
    by_overlap = validate(model, [seq], config(tiny_data, tmp_path, val_exclusion=10))
    near = validate(model, [seq], config(tiny_data, tmp_path, val_exclusion=10, val_criterion="distance",
                                         val_distance_m=6.0))
    wide = validate(model, [seq], config(tiny_data, tmp_path, val_exclusion=10, val_criterion="distance",
                                         val_distance_m=40.0))
    assert 0 < near["val_queries"] < wide["val_queries"]
    assert by_overlap["val_queries"] != near["val_queries"]


def test_listwise_radius_ranks_by_the_sharpened_target_and_regresses_the_plain_one(
        tiny_data: Path, tmp_path: Path) -> None:
    from model.scan_cache import cache_sequence, find_sequences
    from model.train import distance_weight, prepare_sequence, resolve_spec

    with pytest.raises(ValueError, match="listwise_radius_m"):
        TrainConfig(listwise_radius_m=8.0, loss="overlap_cosine")
    with pytest.raises(ValueError, match="listwise_radius_m"):
        TrainConfig(listwise_radius_m=-1.0, loss="overlap_listwise")
    plain_cfg = config(tiny_data, tmp_path, loss="overlap_listwise")
    ranked_cfg = config(tiny_data, tmp_path, loss="overlap_listwise", listwise_radius_m=8.0)
    seq = cache_sequence(find_sequences(str(tiny_data))[0], resolve_spec(plain_cfg.lidar),
                         Path(plain_cfg.cache_dir), progress=False)
    plain, ranked = prepare_sequence(seq, plain_cfg, False), prepare_sequence(seq, ranked_cfg, False)
    assert plain.rank is None and plain.ranking is plain.overlap
    np.testing.assert_array_equal(ranked.overlap, plain.overlap)  # the regression target is unchanged
    weight = distance_weight(seq.poses[ranked.frames], 8.0)
    np.testing.assert_allclose(ranked.rank, plain.overlap * weight, rtol=1e-6)
    xy = seq.poses[ranked.frames, :2, 3]
    far = np.linalg.norm(xy[:, None] - xy[None], axis=-1) >= 8.0
    assert (plain.overlap[far] > 0.3).any()
    assert all(not far[i, ranked.high[i]].any() and not far[i, ranked.mid[i]].any() for i in range(len(far)))


def test_hard_negatives_follow_the_ranking_target() -> None:
    """A frame that overlaps the query but lies beyond the listwise radius (rank 0) is a hard negative."""
    from model.range_image import LidarSpec
    from model.scan_cache import CachedSequence
    from model.train import BatchSampler, TrainingSequence

    n = 4
    spec = LidarSpec.from_dict(SMALL_LIDAR)
    seq = CachedSequence("s", np.ones((n, 16, 120), dtype=np.float16), np.stack([np.eye(4)] * n), spec)
    overlap = np.full((n, n), 0.8, dtype=np.float32)  # one street: every frame overlaps every other
    rank = np.eye(n, dtype=np.float32)
    rank[0, 1] = rank[1, 0] = 0.9  # only frame 1 is near frame 0
    bank = np.array([[1.0, 0.0], [0.0, 1.0], [0.99, 0.14], [0.0, 1.0]], dtype=np.float32)
    empty = [np.zeros(0, dtype=np.int64)] * n
    ts = TrainingSequence(seq, np.arange(n), overlap, empty, empty, empty, empty, bank=bank, rank=rank)
    cfg = TrainConfig(hard_share=1.0, hard_pool=1, augment_roll=False, loss="overlap_listwise",
                      listwise_radius_m=8.0)
    sampler = BatchSampler([ts], cfg, np.random.default_rng(0))
    assert {sampler._partner(ts, 0) for _ in range(20)} == {2}  # the look-alike, not the near frame 1
    sampler.sample()
    both = sampler.last[1]
    np.testing.assert_array_equal(sampler.last_ranking(), np.where(
        np.eye(len(both), dtype=bool), 1.0, rank[np.ix_(both, both)]))


def test_listwise_term_ranks_by_the_rank_target() -> None:
    """batch_loss regresses ``target`` and ranks by ``rank_target``: changing only the rank target changes
    only the listwise term."""
    from model.losses import overlap_cosine_loss, overlap_listwise_loss
    from model.train import batch_loss

    torch.manual_seed(0)
    d = torch.randn(6, 8)
    target = torch.rand(6, 6)
    target = (target + target.T) / 2
    near = torch.eye(6) + torch.diag(torch.ones(5), 1) * 0.5
    cfg = TrainConfig(loss="overlap_listwise", listwise_weight=2.0, listwise_temperature=0.2)
    expected = overlap_cosine_loss(d, d, target) + 2.0 * overlap_listwise_loss(d, d, near, 0.2,
                                                                               exclude_diagonal=True)
    assert batch_loss(cfg, d, d, target, near).item() == pytest.approx(expected.item())
    unsharpened = batch_loss(cfg, d, d, target, target).item()
    assert batch_loss(cfg, d, d, target, near).item() != pytest.approx(unsharpened)


def test_listwise_radius_run_trains_and_resumes_exactly(tiny_data: Path, tmp_path: Path) -> None:
    ranked = {"loss": "overlap_listwise", "pairs": "all", "listwise_radius_m": 8.0, "hard_share": 0.3,
              "hard_refresh_every": 7, "checkpoint_every": 5}
    straight = train(config(tiny_data, tmp_path / "a", steps=12, **ranked))
    assert all(np.isfinite(read_losses(straight.run_dir)))
    train(config(tiny_data, tmp_path / "b", steps=6, **ranked))
    resumed = train(config(tiny_data, tmp_path / "b", steps=12, **ranked))
    assert read_losses(resumed.run_dir) == pytest.approx(read_losses(straight.run_dir), rel=1e-4)


# The tiny frames as a +-45 deg sensor of the same image size sees them (an OS0-like field of view).
WIDE_LIDAR = {**SMALL_LIDAR, "name": "wide", "fov_up_deg": 45.0, "fov_down_deg": 45.0}


def wide_root(tiny_data: Path, tmp_path: Path) -> str:
    """The tiny data under a second root, to be read with WIDE_LIDAR through ``split_lidar``."""
    link = tmp_path / "wide"
    link.symlink_to(tiny_data, target_is_directory=True)
    return str(link)


def test_config_takes_val_roots_and_checks_split_lidar(tiny_data: Path, tmp_path: Path) -> None:
    assert config(tiny_data, tmp_path, val="a").val == ["a"]
    assert config(tiny_data, tmp_path, val="").val == []
    assert config(tiny_data, tmp_path, val=["a", "b"]).val == ["a", "b"]
    wide = config(tiny_data, tmp_path, val=["w"], split_lidar={"w": WIDE_LIDAR})
    assert wide.spec_for("w").fov_up_deg == 45.0 and wide.spec_for(str(tiny_data)).fov_up_deg == 3.0
    with pytest.raises(ValueError, match="neither train nor val"):
        config(tiny_data, tmp_path, split_lidar={"typo": WIDE_LIDAR})
    with pytest.raises(ValueError, match="not lidar's"):
        config(tiny_data, tmp_path, val=["w"], split_lidar={"w": {**WIDE_LIDAR, "width": 60}})


def test_a_split_of_another_geometry_is_read_with_it_and_not_sensor_randomised(
        tiny_data: Path, tmp_path: Path) -> None:
    """Its batches are its own projections (rolled, as the roll is on), while the model geometry's batches
    are re-sampled through other beam tables (sensor_share 1)."""
    from model.scan_cache import cache_sequence, find_sequences
    from model.train import BatchSampler, prepare_sequence

    wide = wide_root(tiny_data, tmp_path)
    cfg = config(tiny_data, tmp_path, train=[str(tiny_data), wide], split_lidar={wide: WIDE_LIDAR},
                 sensor_share=1.0, sensors=["VLP-16"])
    seqs = {root: cache_sequence(find_sequences(root)[0], cfg.spec_for(root), Path(cfg.cache_dir),
                                 progress=False) for root in cfg.train}
    assert not np.array_equal(seqs[wide].ranges[5], seqs[str(tiny_data)].ranges[5])
    prepared = [prepare_sequence(seqs[root], cfg, False) for root in cfg.train]
    sampler = BatchSampler(prepared, cfg, np.random.default_rng(0))

    def is_rolled_frame(img: np.ndarray, frame: np.ndarray) -> bool:
        return any(np.array_equal(img, np.roll(frame, s, axis=1)) for s in range(frame.shape[1]))

    seen = set()
    for _ in range(12):
        q, r, _, _ = sampler.sample()
        ts, both, _ = sampler.last
        own = [is_rolled_frame(img, np.asarray(ts.seq.ranges[ts.frames[i]], dtype=np.float32))
               for img, i in zip(np.concatenate([q, r]), both, strict=True)]
        seen.add(ts.seq.spec.name)
        assert all(own) if ts.seq.spec.name == "wide" else not any(own)
    assert seen == {"wide", "small"}


def test_validation_pools_the_queries_of_every_val_root(tiny_data: Path, tmp_path: Path) -> None:
    wide = wide_root(tiny_data, tmp_path)
    kw = {"steps": 2, "val_every": 2, "val_exclusion": 10}
    one = train(config(tiny_data, tmp_path / "one", val=str(tiny_data), **kw)).best
    other = train(config(tiny_data, tmp_path / "other", val=wide, split_lidar={wide: WIDE_LIDAR}, **kw)).best
    both = train(config(tiny_data, tmp_path / "both", val=[str(tiny_data), wide],
                        split_lidar={wide: WIDE_LIDAR}, **kw)).best
    assert one["val_queries"] > 0 and both["val_queries"] == one["val_queries"] + other["val_queries"]
    pooled = (one["val_recall_at_1"] * one["val_queries"] + other["val_recall_at_1"] * other["val_queries"])
    assert both["val_recall_at_1"] == pytest.approx(pooled / both["val_queries"])


def box_street_points() -> np.ndarray:
    """Dense points on the ground and the walls of a 40 x 16 m box around the origin (a street)."""
    rng = np.random.default_rng(0)
    n = 60_000
    ground = np.column_stack([rng.uniform(-20, 20, n), rng.uniform(-8, 8, n), np.full(n, -1.7)])
    x = rng.uniform(-20, 20, n)
    z = rng.uniform(-1.7, 6.0, n)
    side = np.where(rng.random(n) < 0.5, -8.0, 8.0)
    walls = np.column_stack([x, side, z])
    y = rng.uniform(-8, 8, n // 3)
    end = np.where(rng.random(n // 3) < 0.5, -20.0, 20.0)
    ends = np.column_stack([end, y, rng.uniform(-1.7, 6.0, n // 3)])
    return np.concatenate([ground, walls, ends])


def seen_from(points: np.ndarray, pose: np.ndarray, spec: object) -> np.ndarray:
    from model.baselines.map_closures import transform_points
    from model.range_image import project

    return project(transform_points(points, np.linalg.inv(pose)), spec).range  # world -> sensor frame


@pytest.mark.parametrize("roll", [0, 30, 95])
def test_viewpoint_xy_is_where_a_rolled_and_translated_image_is_seen_from(roll: int) -> None:
    """Roll an image, translate it (Augmenter's shift): the world position viewpoint_xy gives is the one
    from which a real projection, rolled the same way, matches it; the opposite turn does not."""
    from model.augment import shifted
    from model.range_image import LidarSpec
    from model.train import viewpoint_xy

    spec = LidarSpec.from_dict({**SMALL_LIDAR, "beams": 32, "width": 360})
    points = box_street_points()
    yaw = 0.6
    pose = np.eye(4)
    pose[:3, :3] = [[np.cos(yaw), -np.sin(yaw), 0], [np.sin(yaw), np.cos(yaw), 0], [0, 0, 1]]
    pose[:3, 3] = [2.0, -1.0, 0.0]
    view = np.array([[1.5, -1.0]])
    image = shifted(np.roll(seen_from(points, pose, spec), roll, axis=1), spec, *view[0])

    def mismatch(xy: np.ndarray) -> float:
        moved = pose.copy()
        moved[:2, 3] = xy
        real = np.roll(seen_from(points, moved, spec), roll, axis=1)
        both = (real > 0) & (image > 0)
        return float(np.median(np.abs(real[both] - image[both])))

    right = mismatch(viewpoint_xy(pose[None], np.array([roll]), view, spec.width)[0])
    assert right < 0.1
    assert mismatch(pose[:2, 3]) > 2 * right  # the frame's own pose: the labels with translate_labels off
    if roll:
        assert mismatch(viewpoint_xy(pose[None], np.array([-roll]), view, spec.width)[0]) > 4 * right
    unmoved = viewpoint_xy(pose[None], np.array([roll]), np.zeros((1, 2)), spec.width)[0]
    assert unmoved == pytest.approx([2.0, -1.0])


def test_translate_labels_measure_the_ranking_target_from_the_shifted_viewpoints(
        tiny_data: Path, tmp_path: Path) -> None:
    from model.scan_cache import cache_sequence, find_sequences
    from model.train import BatchSampler, planar_weight, prepare_sequence, resolve_spec

    with pytest.raises(ValueError, match="translate_labels"):
        TrainConfig(translate_labels=True)
    kw = {"loss": "overlap_listwise", "listwise_radius_m": 8.0, "translate_m": 2.0}
    fixed_cfg = config(tiny_data, tmp_path, **kw)
    moved_cfg = config(tiny_data, tmp_path, translate_labels=True, **kw)
    seq = cache_sequence(find_sequences(str(tiny_data))[0], resolve_spec(fixed_cfg.lidar),
                         Path(fixed_cfg.cache_dir), progress=False)
    ts = prepare_sequence(seq, moved_cfg, False)
    fixed = BatchSampler([ts], fixed_cfg, np.random.default_rng(0))
    moved = BatchSampler([ts], moved_cfg, np.random.default_rng(0))
    for a, b in zip(fixed.sample(), moved.sample(), strict=True):
        np.testing.assert_array_equal(a, b)  # the same draws: only the ranking target differs
    _, both, xy = moved.last
    frames_xy = seq.poses[ts.frames[both], :2, 3]
    offsets = np.linalg.norm(xy - frames_xy, axis=1)
    assert offsets.max() <= 2.0 + 1e-9 and offsets.max() > 0.5
    expected = ts.overlap[np.ix_(both, both)] * planar_weight(xy, 8.0)
    np.fill_diagonal(expected, 1.0)
    np.testing.assert_allclose(moved.last_ranking(), expected, rtol=1e-6)
    assert not np.allclose(moved.last_ranking(), fixed.last_ranking())
