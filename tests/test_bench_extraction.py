"""bench.extraction on tiny models: the FLOP counter against hand counts, and the row layout."""

from dataclasses import replace

import pytest
import torch

from bench import extraction
from model.cctnet import CCTNetConfig
from model.layers import CircularConv2d


def test_flop_counter_known_values():
    # Linear 4 -> 3 on one row: 4 * 3 multiply-adds = 24 FLOPs
    assert extraction.count_flops(torch.nn.Linear(4, 3), torch.zeros(1, 4)) == 24
    # 1x3 circular conv, 1 -> 2 channels, on 1 x 10: 10 * 2 outputs * 3 taps * 2 = 120 FLOPs
    conv = CircularConv2d(1, 2, (1, 3), bias=False)
    assert extraction.count_flops(conv, torch.zeros(1, 1, 1, 10)) == 120


def test_attention_is_counted():
    layer = torch.nn.MultiheadAttention(8, 2, batch_first=True).eval()
    x = torch.zeros(1, 5, 8)

    class SelfAttention(torch.nn.Module):
        def forward(self, t):
            return layer(t, t, t, need_weights=False)[0]

    # in/out projections: 4 * (5 * 8 * 8) MACs; scores and weighted sum: 2 * (5 * 5 * 8) MACs
    assert extraction.count_flops(SelfAttention(), x) == 2 * (4 * 5 * 8 * 8 + 2 * 5 * 5 * 8)


def test_run_on_tiny_models():
    tiny = CCTNetConfig(height=16, width=32, ccm_channels=(4,) * 9, d_model=8, heads=2, ffn_dim=16,
                        netvlad_clusters=4, descriptor_dim=8)
    configs = {"cctnet": tiny, "overlap_transformer": replace(tiny, arch="overlap_transformer")}
    threads = torch.get_num_threads()
    names = ("cctnet", "overlap_transformer")
    rows = extraction.run(names, batches=(1, 2), repeats=1, threads=1, configs=configs)
    assert torch.get_num_threads() == threads  # restored
    assert [r["model"] for r in rows] == ["cctnet", "overlap_transformer"]
    for r in rows:
        assert r["params_M"] > 0 and r["GFLOPs_per_scan"] > 0
        assert r["ms_per_scan_b1"] > 0 and r["ms_per_scan_b2"] > 0 and r["train_step_s_b12"] > 0
        assert r["cpu_ms_per_scan_b1"] >= 0
    assert rows[1]["ms_per_scan_b1_vs_overlap_transformer"] == pytest.approx(1.0)
    assert rows[1]["train_step_s_b12_vs_overlap_transformer"] == pytest.approx(1.0)
    with pytest.raises(ValueError, match="unknown models"):
        extraction.run(("nope",), configs=configs)


def test_config_from_training_json(tmp_path):
    path = tmp_path / "small.json"
    path.write_text('{"name": "x", "model": {"d_model": 32, "heads": 2, "rtm": false}}')
    config = extraction.config_from_training_json(path, 32, 100)
    assert (config.height, config.width, config.d_model, config.heads, config.rtm) == (32, 100, 32, 2, False)
