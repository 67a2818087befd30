"""Smoke tests of the bench scripts on tiny sizes, plus exact checks of their helpers. No timed assertions."""

from __future__ import annotations

import json

import numpy as np
import pytest

from bench import common, search

# ------------------------------------------------------------------------------------------- common


def test_latency_stats_known_values() -> None:
    st = common.latency_stats([4.0, 1.0, 3.0, 2.0])
    assert st.n == 4
    assert st.mean_ms == pytest.approx(2.5)
    assert st.p50_ms == pytest.approx(2.5)  # linear interpolation between 2 and 3
    assert st.min_ms == 1.0
    assert st.p99_ms == pytest.approx(3.97)  # position 0.99 * 3 = 2.97: 3 + 0.97 * (4 - 3)


def test_latency_stats_rejects_empty() -> None:
    with pytest.raises(ValueError, match="no latency"):
        common.latency_stats([])


def test_time_calls_counts_calls() -> None:
    calls = []
    out = common.time_calls(lambda: calls.append(1), repeats=3, warmup=2)
    assert len(out) == 3 and len(calls) == 5
    assert all(v >= 0 for v in out)
    with pytest.raises(ValueError):
        common.time_calls(lambda: None, repeats=0)


def test_format_table_aligns_and_formats() -> None:
    text = common.format_table([{"a": 1.23456, "b": "x"}, {"a": 10.0, "b": None}])
    lines = text.splitlines()
    assert lines[0].split() == ["a", "b"]
    assert lines[2].split() == ["1.235", "x"]
    assert lines[3].split() == ["10"]
    assert len({len(line) for line in lines}) == 1  # every line padded to the same width


def test_write_result_includes_machine_and_load(tmp_path) -> None:
    path = common.write_result("unit", {"rows": [1]}, tmp_path / "r.json")
    doc = json.loads(path.read_text())
    assert doc["bench"] == "unit" and doc["rows"] == [1]
    assert len(doc["machine"]["loadavg_1_5_15"]) == 3


# ------------------------------------------------------------------------------------------- search


def test_synthetic_map_is_normalised_deterministic_and_clustered() -> None:
    model = search.DescriptorModel(keyframes_per_place=5, places_per_sequence=20)
    a = search.make_map(1000, model)
    b = search.make_map(1000, model)
    assert a.descriptors.shape == (1000, search.DIM) and a.descriptors.dtype == np.float32
    np.testing.assert_allclose(np.linalg.norm(a.descriptors, axis=1), 1.0, atol=1e-5)
    np.testing.assert_array_equal(a.descriptors, b.descriptors)
    st = search.describe(a, seed=0)
    # keyframes of one place are much closer than random pairs, and random pairs share a positive mean
    assert st["same_place_cos_mean"] > st["random_pair_cos_mean"] + 0.2
    assert st["random_pair_cos_mean"] > 0.1


def test_queries_have_the_requested_novel_fraction() -> None:
    smap = search.make_map(500, search.DescriptorModel(novel_query_fraction=0.5))
    xq, novel = search.make_queries(smap, 2000, seed=3)
    assert xq.shape == (2000, search.DIM)
    assert 0.45 < novel.mean() < 0.55
    with pytest.raises(ValueError):
        search.make_map(10, search.DescriptorModel(walk_rho=1.0))


def test_top1_hits_counts_ties_as_hits() -> None:
    gt_ids = np.array([0, 1, 2])
    gt_scores = np.array([0.9, 0.8, 0.7], dtype=np.float32)
    ids = np.array([0, 5, 6])
    scores = np.array([0.9, 0.8, 0.5], dtype=np.float32)  # query 1: other id, same score = tie
    np.testing.assert_array_equal(search.top1_hits(ids, scores, gt_ids, gt_scores), [True, True, False])


def test_search_bench_tiny_run(tmp_path) -> None:
    out = tmp_path / "search.json"
    doc = search.run(sizes=(2000,), queries=40, k=5, ef_search=(8, 2048), nprobe=(1, 4096),
                     model=search.DescriptorModel(keyframes_per_place=5), out=out)
    assert json.loads(out.read_text())["rows"] == doc["rows"]
    rows = {(r["index"].split("(")[0], r["search"]): r for r in doc["rows"]}
    # exact search against exact ground truth must be perfect; so must HNSW with ef >= n (it visits
    # every reachable node) and IVF probing every list
    assert rows[("flat", "-")]["recall@1"] == 1.0
    assert rows[("hnsw", "efSearch=2048")]["recall@1"] == 1.0
    ivf_full = [r for (kind, s), r in rows.items() if kind == "ivf" and s != "nprobe=1"]
    assert ivf_full and all(r["recall@1"] == 1.0 for r in ivf_full)
    # a flat inner-product index stores exactly dim float32 per keyframe, plus a small header
    assert 4 * search.DIM <= rows[("flat", "-")]["bytes_per_kf"] < 4 * search.DIM + 1
    assert rows[("hnsw", "efSearch=8")]["bytes_per_kf"] > rows[("flat", "-")]["bytes_per_kf"]


# ---------------------------------------------------------------------------------------- inference


def _tiny_net():
    import torch

    from model.cctnet import CCTNetConfig, build_model

    torch.manual_seed(0)
    cfg = CCTNetConfig(height=16, width=64, ccm_channels=(4, 4, 8, 8, 8, 8, 8, 8, 8), d_model=16,
                       heads=2, ffn_dim=32, netvlad_clusters=4, descriptor_dim=8)
    net = build_model(cfg)
    # non-trivial BatchNorm statistics, so that folding them is actually exercised
    with torch.no_grad():
        for m in net.modules():
            if isinstance(m, torch.nn.BatchNorm2d):
                m.running_mean.uniform_(-0.5, 0.5)
                m.running_var.uniform_(0.5, 2.0)
                m.weight.uniform_(0.5, 1.5)
                m.bias.uniform_(-0.2, 0.2)
    return net.eval()


def test_fold_batchnorm_preserves_outputs() -> None:
    import torch

    from bench import inference

    net = _tiny_net()
    folded = inference.fold_batchnorm(net)
    assert not any(isinstance(m, torch.nn.BatchNorm2d) for m in folded.modules())
    assert any(isinstance(m, torch.nn.BatchNorm2d) for m in net.modules())  # the original is untouched
    x = torch.rand(3, 1, 16, 64)
    with torch.no_grad():
        torch.testing.assert_close(folded.forward_features(x), net.forward_features(x), atol=1e-5, rtol=1e-4)


def test_cosine_rows_known_values() -> None:
    from bench.inference import cosine_rows

    a = np.array([[1.0, 0.0], [1.0, 1.0], [2.0, 0.0]])
    b = np.array([[0.0, 1.0], [1.0, 1.0], [-1.0, 0.0]])
    np.testing.assert_allclose(cosine_rows(a, b), [0.0, 1.0, -1.0], atol=1e-12)


def test_inference_bench_tiny_run(tmp_path) -> None:
    from bench import inference

    variants = ["eager_no_grad", "inference_mode", "fold_bn", "torch_int8_linear"]
    try:
        import onnxruntime  # noqa: F401

        variants.append("onnxruntime")
    except ImportError:
        pass
    import torch

    from model.cctnet import prepare_input

    rng = np.random.default_rng(0)
    ranges = rng.uniform(1.0, 60.0, (3, 16, 64)).astype(np.float32)
    ranges[rng.random(ranges.shape) < 0.3] = -1.0  # empty pixels, as in real range images
    torch.manual_seed(0)
    doc = inference.run(batches=(1, 2), threads=(1,), variants=tuple(variants), rounds=1,
                        net=_tiny_net(), inputs=prepare_input(ranges), out=tmp_path / "inf.json")
    assert doc["failures"] == {}
    rows = {(r["batch"], r["variant"]): r for r in doc["rows"]}
    assert set(rows) == {(b, v) for b in (1, 2) for v in variants}
    for b in (1, 2):
        base = rows[(b, "eager_no_grad")]
        assert base["min_cos"] == pytest.approx(1.0, abs=1e-6) and base["speedup"] == pytest.approx(1.0)
        # exact reformulations of the same fp32 network must agree to float rounding
        for v in ("inference_mode", "fold_bn", "onnxruntime"):
            if (b, v) in rows:
                assert rows[(b, v)]["min_cos"] > 0.99999, v
                assert rows[(b, v)]["feat_rel_err"] < 1e-4, v
    assert json.loads((tmp_path / "inf.json").read_text())["best_passing"]


def test_inference_unknown_variant_is_reported() -> None:
    from bench import inference

    with pytest.raises(ValueError, match="unknown variant"):
        inference.build_variant("nope", _tiny_net(), 1, None, None)


# ------------------------------------------------------------------------------------- service load


@pytest.mark.e2e
@pytest.mark.slow
def test_service_load_tiny_run(tmp_path) -> None:
    from bench import service_load
    from tests.service_util import make_checkpoint, synthetic_scan

    ckpt = make_checkpoint(tmp_path / "tiny.pt")
    doc = service_load.run(clients=(1, 2), duration_s=0.5, keyframes=4, checkpoint=ckpt,
                           scans=[synthetic_scan(i) for i in range(3)], out=tmp_path / "sl.json")
    rows = {(r["mode"], r["clients"]): r for r in doc["rows"]}
    assert set(rows) == {(m, c) for m in ("micro_batching", "no_batching") for c in (1, 2)}
    for r in rows.values():
        assert r["errors"] == 0 and r["requests"] >= 1
        assert r["rps"] == pytest.approx(r["requests"] / r["detail"]["elapsed_s"])
    # without micro-batching every forward pass holds one scan, whatever the load
    for c in (1, 2):
        assert rows[("no_batching", c)]["mean_batch"] == 1.0 and rows[("no_batching", c)]["raw_batch"] == 1
    assert 1.0 <= rows[("micro_batching", 2)]["mean_batch"] <= 2.0
    assert set(doc["batching_throughput_ratio"]) == {"1", "2"}
    raw = json.loads((tmp_path / "sl.json").read_text())["raw_model"]
    assert set(raw["mean"]) == {"1", "2", "projection_ms"}
    assert raw["mean"]["1"] == pytest.approx(0.5 * (raw["before"]["1"] + raw["after"]["1"]))
    assert doc["post_search_costs"]["k"] == service_load.QUERY_K
    assert doc["post_search_costs"]["estimate_yaw_ms_per_hit"] > 0
    for r in rows.values():
        assert r["raw_ms_per_scan"] == raw["mean"][str(r["raw_batch"])]
        assert r["overhead"] == pytest.approx(1e3 / r["rps"] / r["raw_ms_per_scan"] - 1.0)


@pytest.mark.e2e
@pytest.mark.slow
def test_recognizer_bench_tiny_run(tmp_path) -> None:
    from bench import recognizer
    from tests.service_util import make_checkpoint, synthetic_scan

    ckpt = make_checkpoint(tmp_path / "tiny.pt")
    doc = recognizer.run(keyframes=6, queries=2, checkpoint=ckpt, scans=[synthetic_scan(i) for i in range(3)],
                         out=tmp_path / "r.json", variants={"bev2": {"CCTNET_RERANK_BEV_CANDIDATES": "2"}})
    live = doc["live"]
    assert live["p50_ratio"] == pytest.approx(live["default"]["p50_ms"] / live["descriptor"]["p50_ms"])
    assert live["p50_ratio_default_over_bev2"] == pytest.approx(live["default"]["p50_ms"]
                                                                / live["default_bev2"]["p50_ms"])
    assert live["descriptor"]["server_rerank_ms"] == 0.0 < live["default"]["server_rerank_ms"]
    stages = doc["stage_profile_ms"]
    assert {"decode", "candidates", "read", "align", "bev_register", "places"} <= set(stages)
    cpu = doc["in_process_cpu_ms"]
    assert doc["cpu_ratio_default_over_fast"] == pytest.approx(cpu["default"] / cpu["fast"])
    assert doc["cpu_ratio_default_over_rerank_false"] == pytest.approx(cpu["default"] / cpu["rerank_false"])
    assert json.loads((tmp_path / "r.json").read_text())["config"]["keyframes"] == 6


def test_decode_bench_tiny_run(tmp_path) -> None:
    from bench import decode

    doc = decode.run(scans=1, repeats=2, points=3000, out=tmp_path / "d.json")
    assert doc["config"]["bytes"] == 3000 * 16  # float32 x, y, z, intensity
    stages = {row["stage"]: row for row in doc["stages"]}
    assert set(stages) == {"parse", "projection", "total"}
    assert stages["total"]["cpu_p50_ms"] >= stages["projection"]["cpu_p50_ms"] > 0


@pytest.mark.e2e
@pytest.mark.slow
def test_scale_bench_tiny_run(tmp_path) -> None:
    from bench import scale
    from tests.service_util import make_checkpoint, synthetic_scan

    ckpt = make_checkpoint(tmp_path / "tiny.pt")
    doc = scale.run(sizes=(40, 20), queries=1, checkpoint=ckpt, scans=[synthetic_scan(i) for i in range(3)],
                    out=tmp_path / "s.json", real=12)
    rows = {(r["keyframes"], r["query"]): r for r in doc["rows"]}  # run() checked each map's keyframe count
    assert set(rows) == {(n, q) for n in (20, 40) for q in ("default", "descriptor-only")}
    assert rows[20, "default"]["ratio_to_20"] == 1.0 and rows[40, "default"]["bulk_fill_s"] > 0


def test_nearest_batch_on_ratio_scale() -> None:
    from bench.service_load import nearest_batch

    raw = {"1": 10.0, "4": 5.0, "16": 4.0, "projection_ms": 1.0}
    assert nearest_batch(raw, 1.0) == 1
    assert nearest_batch(raw, 2.5) == 4  # log-distance: 2.5 is nearer 4 than 1
    assert nearest_batch(raw, 9.0) == 16
    assert nearest_batch(raw, 0.5) == 1


def test_matmul_gflops_restores_threads() -> None:
    import torch

    before = torch.get_num_threads()
    assert common.matmul_gflops(1, size=64, repeats=2) > 0
    assert common.matmul_gflops(2, size=64, repeats=2, cpu_time=True) > 0
    assert torch.get_num_threads() == before


def test_participation_ratio_known_values() -> None:
    rng = np.random.default_rng(0)
    # isotropic in 4 dimensions -> about 4; all variance on one axis -> exactly 1
    assert search.participation_ratio(rng.standard_normal((20000, 4))) == pytest.approx(4.0, rel=0.02)
    line = np.zeros((100, 5))
    line[:, 2] = rng.standard_normal(100)
    assert search.participation_ratio(line) == pytest.approx(1.0)


# ------------------------------------------------------------------------- extraction (issue 6 part 1)


def test_extraction_pipeline_tiny_run() -> None:
    from dataclasses import replace

    import torch

    from bench import extraction
    from model.cctnet import CCTNetConfig
    from tests.service_util import TINY_SPEC, synthetic_scan

    tiny = CCTNetConfig(height=TINY_SPEC.beams, width=TINY_SPEC.width, ccm_channels=(4,) * 9, d_model=8,
                        heads=2, ffn_dim=16, netvlad_clusters=4, descriptor_dim=8)
    configs = {"cctnet": tiny, "overlap_transformer": replace(tiny, arch="overlap_transformer")}
    threads = torch.get_num_threads()
    doc = extraction.run_pipeline(batches=(1, 3), threads=(1, 2), repeats=1, configs=configs,
                                  scans=[synthetic_scan(i) for i in range(2)], spec=TINY_SPEC,
                                  matmul_sizes=(64,))
    assert torch.get_num_threads() == threads
    rows = {(r["threads"], r["batch"], r["model"]): r for r in doc["rows"]}
    assert set(rows) == {(t, b, m) for t in (1, 2) for b in (1, 3) for m in extraction.PIPELINE_MODELS}
    assert set(doc["matmul_gflops"]) == {"1", "2"} and min(doc["matmul_gflops"].values()) > 0
    for (t, _, m), r in rows.items():
        assert r["ms_per_scan"] > 0
        if m in configs:
            assert r["GFLOP_per_s"] == pytest.approx(r["GFLOPs_per_scan"] / (r["ms_per_scan"] / 1e3))
            assert r["pct_of_matmul"] == pytest.approx(100 * r["GFLOP_per_s"] / doc["matmul_gflops"][str(t)])
            assert r["GFLOP_per_cpu_s"] == pytest.approx(r["GFLOPs_per_scan"] / (r["cpu_ms_per_scan"] / 1e3))
        else:
            assert "GFLOP_per_s" not in r  # Scan Context and projection are not counted in FLOPs
        if m == "overlap_transformer":
            assert r["vs_overlap_transformer"] == pytest.approx(1.0)
            assert r["cpu_vs_overlap_transformer"] == pytest.approx(1.0)
    with pytest.raises(ValueError, match="unknown models"):
        extraction.run_pipeline(names=("nope",), configs=configs, scans=[synthetic_scan(0)], spec=TINY_SPEC)


# ------------------------------------------------------------------------------------------- rerank


def test_rerank_bench_tiny_run(tmp_path) -> None:
    from bench import rerank

    out = tmp_path / "rerank.json"
    rerank.main(["--candidates", "3,6", "--repeats", "1", "--out", str(out)])
    doc = json.loads(out.read_text())
    assert [r["candidates"] for r in doc["rows"]] == [3, 6]
    for row in doc["rows"]:
        assert row["stage_p50_ms"] == pytest.approx(row["decode_p50_ms"] + row["align_lateral_p50_ms"])
        ratio = row["align_lateral_p50_ms"] / row["align_pooled_p50_ms"]
        assert row["lateral_over_plain"] == pytest.approx(ratio)
        assert 0.0 < row["decode_share"] < 1.0 and row["blob_kib"] > 0
        assert row["stage_cold_p50_ms"] == pytest.approx(row["stage_warm_p50_ms"] + row["ring_keys_p50_ms"])
        assert row["stage_warm_p50_ms"] > row["stage_p50_ms"]
        assert row["stage_bev_p50_ms"] == pytest.approx(row["stage_warm_p50_ms"] + row["bev_p50_ms"])
        assert row["bev_over_lateral"] == pytest.approx(row["bev_p50_ms"] / row["align_lateral_p50_ms"])
        assert row["bev_held_over_built"] == pytest.approx(row["bev_held_p50_ms"] / row["bev_p50_ms"])


def test_rerank_bench_times_other_bev_reaches_against_the_service_s(tmp_path) -> None:
    from bench import rerank

    out = tmp_path / "rerank.json"
    rerank.main(["--candidates", "3", "--repeats", "1", "--bev-reaches", "20/10,20/10/4", "--out", str(out)])
    from model.bev import BevConfig

    rows = json.loads(out.read_text())["bev_reaches"]
    service = BevConfig()
    assert [(r["reach"], r["fft_size"]) for r in rows] == [
        (f"{service.radius_m:g}/{service.max_shift_m:g}/{service.yaw_steps}", service.fft_size),
        (f"20/10/{service.yaw_steps}", 32), ("20/10/4", 32)]
    assert rows[0]["over_service"] == 1.0
    for row in rows[1:]:
        assert row["over_service"] == pytest.approx(row["register_p50_ms"] / rows[0]["register_p50_ms"])


def test_rerank_bench_times_other_bev_fft_sides_against_the_service_s(tmp_path) -> None:
    from bench import rerank
    from model.bev import BevConfig

    out = tmp_path / "rerank.json"
    rerank.main(["--candidates", "2", "--repeats", "2", "--bev-fft-sides", "96,100", "--out", str(out)])
    rows = json.loads(out.read_text())["bev_fft_sides"]
    assert [(r["label"], r["fft_size"]) for r in rows] == [("service", BevConfig().fft_size), ("side 96", 96),
                                                           ("side 100", 100)]
    assert rows[0]["over_service"] == 1.0
    assert rows[2]["over_service"] == pytest.approx(rows[2]["register_p50_ms"] / rows[0]["register_p50_ms"])


def test_the_idle_drift_compares_the_rss_before_and_after_the_load_only() -> None:
    from bench.load import idle_drift_mib_per_min, rss_drift_mib_per_min

    mib = 1024
    # 4 minutes of 5 s samples: idle at 400 MiB, under load 500-650 MiB with growing spikes (what tilts an
    # all-sample slope), idle again at 404 MiB after the load: 1 MiB a minute kept
    rss = [(0.0, 400 * mib)] + [(t, (500 + (100 + t / 2 if t >= 120 and t % 20 else 0)) * mib)
                                for t in range(5, 240, 5)] + [(240.0, 404 * mib)]
    assert rss_drift_mib_per_min(rss) > 8.0
    assert idle_drift_mib_per_min(rss) == pytest.approx(1.0)
    assert idle_drift_mib_per_min(rss[:1]) == idle_drift_mib_per_min([]) == 0.0


@pytest.mark.e2e
@pytest.mark.slow
def test_replicas_bench_tiny_run(tmp_path) -> None:
    from bench import replicas
    from tests.pg_util import ADMIN_URL, postgres_or_skip
    from tests.service_util import TINY_GEOMETRY, make_checkpoint, synthetic_scan

    postgres_or_skip()
    doc = replicas.run(ADMIN_URL, make_checkpoint(tmp_path / "tiny.pt"), keyframes=4,
                       scans=[synthetic_scan(i) for i in range(4)], geometry=TINY_GEOMETRY, writes=3,
                       clients=2, duration_s=0.5, rounds=1, index_keyframes=2000, store_writers=2,
                       store_seconds=0.5, out=tmp_path / "r.json")
    assert doc["visibility"]["writes"] == 3
    assert 0 < doc["visibility"]["p50_ms"] < replicas.VISIBLE_TIMEOUT_S * 1e3
    for mode in ("one", "two"):
        assert doc["throughput"][mode]["errors"] == 0 and doc["throughput"][mode]["rps"] > 0
    assert doc["throughput"]["two_over_one"] == pytest.approx(
        doc["throughput"]["two"]["rps"] / doc["throughput"]["one"]["rps"])
    assert doc["database"]["keyframes"] == 4 + 3 and doc["database"]["mean_descriptor_bytes"] == 32 * 4
    assert doc["store_writes"]["writes"] > 0 and doc["index_memory"]["keyframes"] == 2000
    assert json.loads((tmp_path / "r.json").read_text())["bench"] == "replicas"
