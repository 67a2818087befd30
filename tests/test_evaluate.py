"""The evaluation protocol on hand-made sequences, and `cctnet eval` end to end on the tiny preset."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from model.evaluation import EvalConfig, evaluate_scorer, ground_truth
from model.range_image import LidarSpec
from model.scan_cache import CachedSequence

SPEC = LidarSpec("small", beams=16, width=120, fov_up_deg=3.0, fov_down_deg=25.0, max_range=80.0)


def line_sequence(n: int) -> CachedSequence:
    """Frames on a line, 1 m apart; then the same line driven back (frame i revisits frame 2n-1-i)."""
    xs = np.r_[np.arange(n), np.arange(n)[::-1]].astype(np.float64)
    poses = np.stack([np.eye(4)] * len(xs))
    poses[:, 0, 3] = xs
    ranges = np.full((len(xs), *SPEC.shape), -1.0, dtype=np.float16)
    return CachedSequence("line", ranges, poses, SPEC)


class OracleScorer:
    """Scores by negative distance, except that queries in ``wrong`` prefer the farthest frame."""

    name = "oracle"

    def __init__(self, seq: CachedSequence, wrong: set[int]) -> None:
        self.xy = seq.poses[:, :2, 3]
        self.wrong = wrong

    def scores(self, query: int, database: np.ndarray) -> np.ndarray:
        d = np.linalg.norm(self.xy[database] - self.xy[query], axis=1)
        return d if query in self.wrong else -d


def test_protocol_counts_queries_and_recall_with_distance_criterion() -> None:
    seq = line_sequence(20)  # 40 frames
    cfg = EvalConfig(exclusion=5, criterion="distance", distance_threshold=0.5)
    gt = ground_truth(seq, cfg, cache_dir=None, progress=False)
    # Frame i >= 20 sits at x = 39 - i, where frame 39 - i was; that frame is in the database when
    # 39 - i < i - 5, i.e. i >= 23. Frames 20..22 have databases but no match within 0.5 m.
    perfect = evaluate_scorer(OracleScorer(seq, set()), seq, gt, cfg)
    assert perfect.queries_with_match == 17
    assert perfect.queries_evaluated == 40 - 6
    assert perfect.recall_at_1 == 1.0 and perfect.recall_at_1pct == 1.0
    wrong = {25, 30, 35, 38}
    flawed = evaluate_scorer(OracleScorer(seq, wrong), seq, gt, cfg)
    assert flawed.recall_at_1 == pytest.approx(13 / 17)
    assert flawed.ar[-1] < 1.0 or flawed.recall_at_1 < 1.0
    assert {r["query"] for r in flawed.top1 if not r["correct"] and r["has_match"]} == wrong


class PlaceScorer:
    """Puts each query's nearest frame at rank ``place`` (0-based): just below the frame ranked there by
    distance (ties in distance are broken by frame index, so every rank is one frame)."""

    def __init__(self, seq: CachedSequence, place: int) -> None:
        self.xy = seq.poses[:, :2, 3]
        self.place = place
        self.name = f"rank {place}"

    def scores(self, query: int, database: np.ndarray) -> np.ndarray:
        scores = -np.linalg.norm(self.xy[database] - self.xy[query], axis=1) - 1e-6 * database
        if len(scores) > self.place:
            order = np.argsort(-scores)
            scores[order[0]] = scores[order[self.place]] - 1e-7
        return scores


def test_recall_at_one_percent_per_query_against_per_sequence() -> None:
    seq = line_sequence(100)  # 200 frames: one N of round(2.0) = 2 for every query
    cfg = EvalConfig(exclusion=5, criterion="distance", distance_threshold=0.5)
    gt = ground_truth(seq, cfg, cache_dir=None, progress=False)
    result = evaluate_scorer(PlaceScorer(seq, 1), seq, gt, cfg, with_yaw=False)
    # Queries 103..199 have their one match (frame 199 - i) in the database, always at rank 1 (0-based).
    assert result.queries_with_match == 97
    assert result.recall_at_1 == 0.0
    assert result.recall_at_1pct_sequence == 1.0
    # Per query, N = round((i - 5) / 100) is 2 only from i = 155 on (np.round(1.5) = 2): 45 queries.
    assert result.recall_at_1pct == pytest.approx(45 / 97)


def test_recall_at_sequence_percent_ranks_deeper_than_top_n() -> None:
    # 350 frames: N = round(3.5) = 4 for every query, deeper than top_n = 2, and different from what the
    # largest database (249 frames), or the queries evaluated, would give (2).
    seq = line_sequence(175)
    cfg = EvalConfig(exclusion=100, criterion="distance", distance_threshold=0.5, top_n=2)
    gt = ground_truth(seq, cfg, cache_dir=None, progress=False)
    at_three = evaluate_scorer(PlaceScorer(seq, 3), seq, gt, cfg, with_yaw=False)
    # Frame i >= 175 revisits frame 349 - i, in the database from i = 225 on: 125 queries.
    assert at_three.queries_with_match == 125
    assert at_three.recall_at_1pct_sequence == 1.0
    assert at_three.recall_at_1pct == 0.0  # own databases of 125-249 frames: N = 1 or 2
    assert at_three.ar == [0.0, 0.0]
    at_four = evaluate_scorer(PlaceScorer(seq, 4), seq, gt, cfg, with_yaw=False)
    assert at_four.recall_at_1pct_sequence == 0.0


def room_sequence() -> CachedSequence:
    """Scans of one walled room: frames 0-9 drive out along x, frames 10-19 come back, then a far jump."""
    from model.range_image import project
    from tests.test_overlap import box_room

    world = box_room(np.random.default_rng(0), 20000)
    xs = np.r_[np.arange(0.0, 20.0, 2.0), np.arange(18.0, -2.0, -2.0), [500.0, 502.0]]
    poses = np.stack([np.eye(4)] * len(xs))
    poses[:, 0, 3] = xs - 10.0
    ranges = np.stack([project(world - p[:3, 3], SPEC).range for p in poses]).astype(np.float16)
    return CachedSequence("room", ranges, poses, SPEC)


def test_overlap_ground_truth_is_lazy_exact_and_cached(tmp_path: Path) -> None:
    from model.overlap import overlap

    seq = room_sequence()
    cfg = EvalConfig(exclusion=3)
    gt = ground_truth(seq, cfg, tmp_path, progress=False)
    n = len(seq)
    for q in range(cfg.exclusion + 1, n):
        db = np.arange(0, q - cfg.exclusion)
        brute = [overlap(np.asarray(seq.ranges[q], np.float32), np.asarray(seq.ranges[r], np.float32),
                         seq.poses[q], seq.poses[r], SPEC) for r in db]
        assert gt.has_match(q, db) == (max(brute) > cfg.overlap_threshold), q
        np.testing.assert_allclose(gt.overlaps(q, db), brute, atol=2e-3)
    # The far frames (500 m away) have no match and their overlaps were never computed.
    assert not gt.has_match(n - 1, np.arange(n - 4))
    assert not any(q >= n - 2 for q, _ in gt.memo)
    again = ground_truth(seq, cfg, tmp_path, progress=False)
    assert again.pairs_computed == 0 and len(again.memo) >= 1


def test_config_validation() -> None:
    with pytest.raises(ValueError, match="criterion"):
        EvalConfig(criterion="iou")
    with pytest.raises(ValueError, match="exclusion"):
        EvalConfig(exclusion=-1)


@pytest.fixture(scope="module")
def tiny_data(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from sim.generate import generate_preset

    out = tmp_path_factory.mktemp("tiny")
    generate_preset("tiny", 0, out, show_progress=False)
    return out


def tiny_checkpoint(path: Path, seed: int) -> Path:
    """A random-weight 16 x 120 CCTNet (SPEC) saved at ``path``: enough for the protocol's plumbing."""
    import torch

    from model.cctnet import CCTNetConfig, build_model
    from model.checkpoint import save_checkpoint

    torch.manual_seed(seed)
    net = build_model(CCTNetConfig(height=16, width=120, ccm_channels=(4, 4, 8, 8, 8, 8, 8, 8, 8), d_model=16,
                                   heads=2, ffn_dim=32, netvlad_clusters=8, descriptor_dim=16))
    save_checkpoint(path, net, SPEC, {"name": "tiny"})
    return path


def test_cli_eval_end_to_end_on_tiny(tiny_data: Path, tmp_path: Path) -> None:
    from typer.testing import CliRunner

    from model.recognition import profile_config
    from service.cli import app

    ckpt = tiny_checkpoint(tmp_path / "tiny.pt", seed=0)
    out = tmp_path / "eval"
    args = ["eval", "--split", str(tiny_data), "--checkpoint", f"Tiny={ckpt}", "--out", str(out),
            "--exclusion", "10", "--cache", str(tmp_path / "cache"), "--profile", "default",
            "--profile", "fast", "--set", "candidates=5", "--set", "ring_key_candidates=3",
            "--set", "lateral_offsets_m=[0,-1.5,1.5]", "--set", "min_separation_m=5"]
    result = CliRunner().invoke(app, args)
    assert result.exit_code == 0, result.output
    table = json.loads((out / "00" / "results.json").read_text())
    names = [m["name"] for m in table["methods"]]
    label = "candidates=5 ring_key_candidates=3 lateral_offsets_m=[0, -1.5, 1.5] min_separation_m=5"
    assert names == ["Tiny", f"Tiny default {label}", f"Tiny fast {label}", "Scan Context", "Fast Histogram"]
    overrides = {"candidates": 5, "ring_key_candidates": 3, "lateral_offsets_m": [0, -1.5, 1.5],
                 "min_separation_m": 5}
    resolved = table["recognizer_profiles"]
    assert resolved[f"default {label}"] == json.loads(profile_config("default", overrides).model_dump_json())
    assert resolved[f"fast {label}"]["rerank"] is False
    for m in table["methods"]:
        assert m["queries_with_match"] > 0
        assert 0.0 <= m["recall_at_1"] <= m["recall_at_1pct"] <= 1.0 or math.isclose(
            m["recall_at_1"], m["recall_at_1pct"])
        assert m["ar"] == sorted(m["ar"])
    assert all(m["yaw_error_mean_deg"] is not None for m in table["methods"][:3])  # the network's rows
    sweep = table["movables"]
    assert sum(sweep["queries"]) == table["methods"][0]["queries_with_match"]
    # the tiny route drives its loop, then the loop in reverse: both directions are counted
    directions = table["directions"]
    assert sum(directions["queries"]) == table["methods"][0]["queries_with_match"]
    assert min(directions["queries"]) > 0 and "Recall@1 by revisit direction" in result.output
    nearest = table["nearest_frame"]
    assert sum(nearest["queries"]) == table["methods"][0]["queries_with_match"]
    assert "Recall@1 by nearest-frame distance" in result.output
    assert sweep["edges_movable_share"] == sorted(sweep["edges_movable_share"])
    for png in ("pr_curves.png", "recall_at_n.png", "trajectory.png", "recall_vs_movables.png"):
        assert (out / "00" / png).stat().st_size > 1000
    assert "R@1%" in result.output


def test_cli_eval_resamples_another_sensor_onto_the_model_input(tiny_data: Path, tmp_path: Path) -> None:
    # --lidar VLP-16 (16 x 900) for a 16 x 120 model: scans projected as the VLP-16 sees them, then
    # resampled onto the model's rows and columns, as the service keeps a VLP-16 map; a bad name is a 2.
    from typer.testing import CliRunner

    from model.range_image import get_preset
    from service.cli import app

    ckpt = tiny_checkpoint(tmp_path / "tiny.pt", seed=0)
    assert get_preset("VLP-16").shape != SPEC.shape
    base = ["eval", "--split", str(tiny_data), "--checkpoint", f"Tiny={ckpt}", "--exclusion", "10",
            "--cache", str(tmp_path / "cache"), "--profile", "fast", "--baselines", "none"]
    result = CliRunner().invoke(app, [*base, "--lidar", "VLP-16", "--out", str(tmp_path / "vlp")])
    assert result.exit_code == 0, result.output
    (info,) = [json.loads(p.read_text()) for p in (tmp_path / "cache").glob("*/info.json")]
    assert info["sensor"]["name"] == "VLP-16"
    assert (info["spec"]["beams"], info["spec"]["width"]) == SPEC.shape
    table = json.loads((tmp_path / "vlp" / "00" / "results.json").read_text())
    assert table["methods"][0]["queries_with_match"] > 0
    result = CliRunner().invoke(app, [*base, "--lidar", "VLP-99", "--out", str(tmp_path / "bad")])
    assert result.exit_code == 2 and "unknown LiDAR preset" in result.output


def test_cli_eval_refuses_bad_profiles_and_overrides(tmp_path: Path) -> None:
    from typer.testing import CliRunner

    from service.cli import app

    for args, message in ((["--set", "lateral_offsets_m=[3.6]"], "lateral offsets must"),
                          (["--profile", "nope"], "unknown recogniser profile"),
                          (["--set", "bogus=1"], "unknown recogniser field"),
                          (["--set", "candidates"], "expected key=value"),
                          (["--set", "bev_weight=0", "--set", "verify_weight=1"], "needs the BEV term")):
        result = CliRunner().invoke(app, ["eval", "--split", str(tmp_path), *args])
        assert result.exit_code == 2, (args, result.output)
        assert message in result.output, (args, result.output)


def test_cli_eval_help_fits_one_screen_and_the_default_checkpoint_is_the_packaged_one(tmp_path: Path,
                                                                                      monkeypatch) -> None:
    from typer.testing import CliRunner

    from model import PACKAGED_CHECKPOINT
    from service.cli import app

    monkeypatch.chdir(tmp_path)  # any folder but the repository's
    assert PACKAGED_CHECKPOINT.is_absolute() and PACKAGED_CHECKPOINT.is_file()
    result = CliRunner().invoke(app, ["eval", "--help"], env={"COLUMNS": "120"}, terminal_width=120)
    assert result.exit_code == 0 and len(result.output.splitlines()) <= 40, result.output
    assert "--rerank" not in result.output and "--profile" in result.output and "--set" in result.output
    result = CliRunner().invoke(app, ["eval", "--split", str(tmp_path / "none"), "--baselines", "none"])
    assert "CheckpointError" not in repr(result.exception) and "file not found" not in result.output


def test_path_exclusion_keeps_frames_more_than_that_much_path_before_the_query() -> None:
    from model.evaluation import database_of, path_lengths

    poses = np.stack([np.eye(4)] * 8)
    poses[:, 0, 3] = [0.0, 1.0, 2.0, 2.0, 2.0, 2.0, 3.0, 10.0]  # stands still at x = 2 for four frames
    path = path_lengths(poses)
    assert path.tolist() == [0.0, 1.0, 2.0, 2.0, 2.0, 2.0, 3.0, 10.0]
    frames = EvalConfig(exclusion=1)
    assert database_of(6, frames, path).tolist() == [0, 1, 2, 3, 4]
    both = EvalConfig(exclusion=1, exclude_path_m=1.5)
    assert database_of(6, both, path).tolist() == [0, 1]  # path 3.0: frames with path < 1.5
    assert database_of(5, both, path).tolist() == [0]  # path 2.0: frame 1 is only 1.0 m back
    assert database_of(7, both, path).tolist() == [0, 1, 2, 3, 4, 5]  # the frame window binds
    with pytest.raises(ValueError, match="path lengths"):
        database_of(6, both)
    with pytest.raises(ValueError):
        EvalConfig(exclude_path_m=-1.0)


def test_cli_eval_onnx_backend_reproduces_torch_encodings(tiny_data: Path, tmp_path: Path) -> None:
    pytest.importorskip("onnxruntime", reason="the onnx backend is optional")
    from typer.testing import CliRunner

    from model.evaluation import build_scorers
    from model.scan_cache import cache_sequence, find_sequences
    from service.cli import app

    ckpt = tiny_checkpoint(tmp_path / "tiny.pt", seed=1)
    counted = {}
    for backend in ("torch", "onnx"):
        out = tmp_path / backend
        args = ["eval", "--split", str(tiny_data), "--checkpoint", f"Tiny={ckpt}", "--out", str(out),
                "--exclusion", "10", "--cache", str(tmp_path / "cache"), "--baselines", "none",
                "--profile", "none", "--backend", backend]
        result = CliRunner().invoke(app, args)
        assert result.exit_code == 0, result.output
        (method,) = json.loads((out / "00" / "results.json").read_text())["methods"]
        counted[backend] = method["queries_with_match"]
    assert counted["onnx"] == counted["torch"] > 0
    # A random tiny net gives nearly equal descriptors to all scans (similarities ~1 - 1e-4), so Recall@1
    # itself turns on float-level ties and is no test of the backend. The encodings and each query's best
    # similarity are: they must agree to float precision (the shipped model gives identical tables on the
    # test split, docs/benchmarks.md).
    seq = cache_sequence(find_sequences(tiny_data)[0], SPEC, tmp_path / "cache", progress=False)
    config = EvalConfig(exclusion=10)
    by_backend = {b: build_scorers(seq, config, [("Tiny", ckpt)], [], progress=False, backend=b)[0]
                  for b in ("torch", "onnx")}
    np.testing.assert_allclose(by_backend["onnx"].db, by_backend["torch"].db, atol=1e-5)
    for query in range(config.exclusion + 1, len(seq)):
        db = np.arange(query - config.exclusion)
        best = [float(np.max(by_backend[b].scores(query, db))) for b in ("torch", "onnx")]
        assert best[1] == pytest.approx(best[0], abs=1e-6)
    result = CliRunner().invoke(app, ["eval", "--split", str(tiny_data), "--checkpoint", f"Tiny={ckpt}",
                                      "--out", str(tmp_path / "x"), "--cache", str(tmp_path / "cache"),
                                      "--baselines", "none", "--backend", "tpu"])
    assert result.exit_code != 0 and "unknown backend" in str(result.exception)


def test_pooled_rows_weight_each_sequence_by_its_queries() -> None:
    from model.evaluation.report import MethodResult, format_pooled, pooled_rows

    def result(name: str, r1: float, r1pct: float, queries: int) -> MethodResult:
        return MethodResult(name, r1, r1pct, [r1] * 5, 0.5, queries, queries)

    # 2 of 6 and 10 of 96 right: 12 of 102, not the mean of the two figures (0.219)
    first = [result("net", 2 / 6, 4 / 6, 6), result("sc", 4 / 6, 5 / 6, 6)]
    second = [result("net", 10 / 96, 14 / 96, 96), result("sc", 32 / 96, 40 / 96, 96),
              result("fh", 0.5, 0.5, 96)]
    rows = {r["name"]: r for r in pooled_rows([first, second, [result("net", 0.0, 0.0, 0)]])}
    assert list(rows) == ["net", "sc", "fh"]
    assert rows["net"]["recall_at_1"] == pytest.approx(12 / 102) and rows["net"]["queries"] == 102
    assert rows["net"]["recall_at_1pct"] == pytest.approx(18 / 102) and rows["net"]["sequences"] == 2
    assert rows["sc"]["recall_at_1"] == pytest.approx(36 / 102)
    assert rows["fh"]["queries"] == 96 and rows["fh"]["recall_at_1"] == 0.5
    assert "0.118" in format_pooled(list(rows.values()))


def test_revisit_direction_from_the_nearest_earlier_frame_and_its_recall() -> None:
    from model.evaluation.protocol import is_reverse_revisit
    from model.evaluation.report import MethodResult, direction_breakdown, format_directions

    def pose(x: float, heading_deg: float) -> np.ndarray:
        c, s = np.cos(np.radians(heading_deg)), np.sin(np.radians(heading_deg))
        p = np.eye(4)
        p[:2, :2] = [[c, -s], [s, c]]
        p[0, 3] = x
        return p

    # frames 0-2 drive east; 3 comes back near frame 1 facing west, 4 near frame 2 facing east (by 89 deg)
    poses = np.stack([pose(0, 0), pose(10, 0), pose(20, 0), pose(10.5, 180), pose(19, 89)])
    db = np.arange(3)
    assert is_reverse_revisit(poses, 3, db) and not is_reverse_revisit(poses, 4, db)
    assert is_reverse_revisit(poses, 4, db, reverse_deg=80.0)

    def result(name: str, correct: list[bool]) -> MethodResult:
        rows = [{"query": q, "correct": c, "has_match": True, "reverse": rev}
                for q, c, rev in zip((3, 4, 5), correct, (True, False, False), strict=True)]
        rows.append({"query": 6, "correct": False, "has_match": False})  # not counted
        return MethodResult(name, 0.0, 0.0, [], 0.0, 3, 4, top1=rows)

    one = direction_breakdown([[result("a", [True, True, False]), result("b", [False, True, True])]])
    assert one["queries"] == [2, 1]
    assert one["recall_at_1"] == {"a": [0.5, 1.0], "b": [1.0, 0.0]}
    pooled = direction_breakdown([[result("a", [True, True, False])], [result("a", [False, True, True])]])
    assert pooled["queries"] == [4, 2] and pooled["recall_at_1"]["a"] == [0.75, 0.5]
    assert "reverse" in format_directions(pooled)


def test_recall_grouped_by_the_distance_to_the_nearest_database_frame() -> None:
    from model.evaluation.protocol import nearest_frame
    from model.evaluation.report import MethodResult, format_nearest_frames, nearest_frame_breakdown

    poses = np.tile(np.eye(4), (4, 1, 1))
    poses[:, 0, 3] = [0.0, 3.0, 10.0, 6.5]
    assert nearest_frame(poses, 3, np.arange(3)) == (1, 3.5)
    assert nearest_frame(poses, 3, np.array([0, 2])) == (2, 3.5)

    def result(name: str, correct: list[bool]) -> MethodResult:
        # queries 1 m, 2.5 m, 3.5 m, 3.9 m and 9 m from their nearest database frame; one without a match
        rows = [{"query": q, "correct": c, "has_match": True, "nearest_m": m}
                for q, c, m in zip(range(5), correct, (1.0, 2.5, 3.5, 3.9, 9.0), strict=True)]
        rows.append({"query": 9, "correct": False, "has_match": False})
        return MethodResult(name, 0.0, 0.0, [], 0.0, 5, 6, top1=rows)

    one = nearest_frame_breakdown([[result("a", [True, False, True, False, False])]])
    assert one["edges_m"] == [0.0, 2.0, 3.0, 4.0, 8.0] and one["queries"] == [1, 1, 2, 0, 1]
    assert one["recall_at_1"]["a"] == [1.0, 0.0, 0.5, None, 0.0]
    pooled = nearest_frame_breakdown([[result("a", [True, False, True, False, False])],
                                      [result("a", [True, True, True, True, True])]], edges_m=(0.0, 3.0))
    assert pooled["queries"] == [4, 6] and pooled["recall_at_1"]["a"] == [0.75, 4 / 6]
    text = format_nearest_frames(one)
    assert "0-2 m" in text and "3-4 m" in text and "4-8 m" not in text and ">=8 m" in text


def test_fusion_weight_sweep_replays_the_recogniser_exactly(tiny_data: Path, tmp_path: Path) -> None:
    """bench.fusion_weights re-orders each query's recorded candidates per weight pair; at the profile's own
    weights the replay must be the recogniser's answer on every query and score what `cctnet eval` scores."""
    from bench import fusion_weights
    from model.checkpoint import load_model
    from model.evaluation.scorers import NetworkScorer, RecognizerScorer
    from model.recognition import profile_config
    from model.scan_cache import cache_sequence, find_sequences

    own = profile_config("default", {"verify_top": 0})
    ckpt = tiny_checkpoint(tmp_path / "tiny.pt", seed=0)
    cache, out = tmp_path / "cache", tmp_path / "sweep.json"
    grid = ["--descriptor-weights", f"0,{own.descriptor_weight},5", "--bev-weights", f"{own.bev_weight},0"]
    fusion_weights.main(["--checkpoint", str(ckpt), "--split", str(tiny_data), "--exclusion", "10",
                         "--criterion", "distance", *grid, "--check-every", "1", "--cache", str(cache),
                         "--out", str(out)])
    (found,) = json.loads(out.read_text())["sequences"]
    assert found["checked"] > 0
    # a rerun with the records kept replays them without re-scoring, to the same figures
    records = tmp_path / "records"
    for _ in range(2):
        fusion_weights.main(["--checkpoint", str(ckpt), "--split", str(tiny_data), "--exclusion", "10",
                             "--criterion", "distance", *grid, "--cache", str(cache), "--out", str(out),
                             "--records", str(records)])
        (again,) = json.loads(out.read_text())["sequences"]
        assert again["rows"] == found["rows"]
        assert again["recorded_recall_at_1"] == found["recorded_recall_at_1"]
    assert again["checked"] == 0 and len(list(records.iterdir())) == 1
    rows = {(r["descriptor_weight"], r["bev_weight"]): r for r in found["rows"]}
    assert len(rows) == 6
    assert rows[(own.descriptor_weight, own.bev_weight)]["recall_at_1"] == found["recorded_recall_at_1"]

    config = EvalConfig(exclusion=10, criterion="distance")
    seq = cache_sequence(find_sequences(str(tiny_data))[0], SPEC, cache)
    served = RecognizerScorer(NetworkScorer(load_model(ckpt), seq, config, progress=False), own, "default")
    expected = evaluate_scorer(served, seq, ground_truth(seq, config, cache, progress=False), config)
    assert found["recorded_recall_at_1"] == expected.recall_at_1
