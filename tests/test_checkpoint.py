from dataclasses import replace

import numpy as np
import pytest
import torch

from model.cctnet import CCTNetConfig, build_model, prepare_input
from model.checkpoint import FORMAT_VERSION, CheckpointError, file_sha256, load_model, save_checkpoint
from model.range_image import LidarSpec

SPEC = LidarSpec("test-16", beams=16, width=40, fov_up_deg=15.0, fov_down_deg=15.0, max_range=80.0)
TINY = CCTNetConfig(
    height=16, width=40, ccm_channels=(4, 4, 8, 8, 8, 8, 8, 8, 8), d_model=16, heads=2, ffn_dim=32,
    netvlad_clusters=8, descriptor_dim=16,
)
META = {"name": "tiny", "version": "0.0.1", "epochs": 3, "recall@1": 0.5}


def _ranges(batch: int = 3, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    r = rng.uniform(1.0, 70.0, (batch, *SPEC.shape)).astype(np.float32)
    r[rng.random(r.shape) < 0.3] = -1.0
    return r


def _trained_looking_net(config: CCTNetConfig = TINY) -> torch.nn.Module:
    """Random weights plus non-trivial BatchNorm statistics, so that the buffers are part of the test."""
    torch.manual_seed(0)
    net = build_model(config).train()
    with torch.no_grad():
        net(prepare_input(_ranges(4, seed=9)))
    return net.eval()


@pytest.mark.parametrize("arch", ["cctnet", "overlap_transformer"])
def test_round_trip_reproduces_outputs_and_fields(tmp_path, arch):
    net = _trained_looking_net(replace(TINY, arch=arch))
    path = tmp_path / "m.pt"
    sha = save_checkpoint(path, net, SPEC, META)
    assert sha == file_sha256(path) and len(sha) == 64
    loaded = load_model(path)
    assert loaded.config == net.config and loaded.spec == SPEC and loaded.meta == META
    assert (loaded.name, loaded.version, loaded.checksum) == ("tiny", "0.0.1", sha)
    assert not loaded.net.training
    r = _ranges()
    desc, feats = loaded.encode(r)
    assert desc.dtype == np.float32 and feats.dtype == np.float32
    assert desc.shape == (3, 16) and feats.shape == (3, 16, 40)
    with torch.no_grad():
        x = prepare_input(r)
        np.testing.assert_allclose(desc, net(x).numpy(), atol=1e-6)
        np.testing.assert_allclose(feats, net.forward_features(x).numpy(), atol=1e-5)


def test_defaults_for_name_and_version(tmp_path):
    path = tmp_path / "plain.pt"
    sha = save_checkpoint(path, _trained_looking_net(), SPEC)
    loaded = load_model(path)
    assert loaded.name == "plain" and loaded.version == sha[:12] and loaded.meta == {}


def test_half_precision_storage(tmp_path):
    net = _trained_looking_net()
    save_checkpoint(tmp_path / "f32.pt", net, SPEC, META)
    save_checkpoint(tmp_path / "f16.pt", net, SPEC, META, half=True)
    assert (tmp_path / "f16.pt").stat().st_size < (tmp_path / "f32.pt").stat().st_size
    stored = torch.load(tmp_path / "f16.pt", weights_only=True)
    assert stored["weights_dtype"] == "float16"
    floats = [v for v in stored["state_dict"].values() if v.is_floating_point()]
    assert floats and all(v.dtype == torch.float16 for v in floats)
    loaded = load_model(tmp_path / "f16.pt")
    assert all(p.dtype == torch.float32 for p in loaded.net.parameters())
    desc16, _ = loaded.encode(_ranges())
    desc32, _ = load_model(tmp_path / "f32.pt").encode(_ranges())
    np.testing.assert_allclose(desc16, desc32, atol=1e-2)


def test_encode_in_chunks_and_empty_batch(tmp_path, monkeypatch):
    save_checkpoint(tmp_path / "m.pt", _trained_looking_net(), SPEC)
    loaded = load_model(tmp_path / "m.pt")
    r = _ranges(5)
    whole = loaded.encode(r)
    monkeypatch.setattr("model.checkpoint.ENCODE_CHUNK", 2)
    chunked = loaded.encode(r)
    for a, b in zip(whole, chunked, strict=True):
        np.testing.assert_allclose(a, b, atol=1e-6)
    desc, feats = loaded.encode(np.zeros((0, *SPEC.shape), dtype=np.float32))
    assert desc.shape == (0, 16) and feats.shape == (0, 16, 40)


def test_encode_rejects_wrong_geometry(tmp_path):
    save_checkpoint(tmp_path / "m.pt", _trained_looking_net(), SPEC)
    loaded = load_model(tmp_path / "m.pt")
    with pytest.raises(ValueError, match=r"\[B, 16, 40\]"):
        loaded.encode(np.zeros((1, 16, 41), dtype=np.float32))


def test_save_refuses_spec_that_does_not_match_the_model(tmp_path):
    with pytest.raises(ValueError, match="does not match spec"):
        save_checkpoint(tmp_path / "m.pt", _trained_looking_net(), replace(SPEC, width=50))


def _payload(tmp_path):
    path = tmp_path / "m.pt"
    save_checkpoint(path, _trained_looking_net(), SPEC, META)
    return torch.load(path, weights_only=True)


def test_missing_file(tmp_path):
    with pytest.raises(CheckpointError, match="file not found"):
        load_model(tmp_path / "nope.pt")


def test_garbage_and_truncated_files(tmp_path):
    (tmp_path / "junk.pt").write_bytes(b"definitely not a checkpoint")
    with pytest.raises(CheckpointError, match="corrupt"):
        load_model(tmp_path / "junk.pt")
    save_checkpoint(tmp_path / "m.pt", _trained_looking_net(), SPEC)
    data = (tmp_path / "m.pt").read_bytes()
    (tmp_path / "cut.pt").write_bytes(data[: len(data) // 2])
    with pytest.raises(CheckpointError, match="corrupt"):
        load_model(tmp_path / "cut.pt")


@pytest.mark.parametrize(
    ("change", "message"),
    [
        (lambda p: p.update(format="something-else"), "not a cctnet-checkpoint"),
        (lambda p: p.update(format_version=FORMAT_VERSION + 1), "format version"),
        (lambda p: p.pop("spec"), "missing fields"),
        (lambda p: p["config"].update(netvlad_clusters=4), "weights do not match the config"),
        (lambda p: p["config"].update(rtm=False), "weights do not match the config"),
        (lambda p: p["config"].update(height=32), "does not match spec"),
        (lambda p: p["config"].update(heads=3), "invalid config"),
        (lambda p: p["spec"].update(beams=0), "invalid config or spec"),
    ],
)
def test_mismatched_or_foreign_content_is_refused(tmp_path, change, message):
    payload = _payload(tmp_path)
    change(payload)
    torch.save(payload, tmp_path / "bad.pt")
    with pytest.raises(CheckpointError, match=message):
        load_model(tmp_path / "bad.pt")


def test_atomic_write_leaves_no_temp_file(tmp_path):
    save_checkpoint(tmp_path / "sub" / "m.pt", _trained_looking_net(), SPEC)
    assert sorted(p.name for p in (tmp_path / "sub").iterdir()) == ["m.pt"]


@pytest.mark.skipif(torch.cuda.is_available(), reason="checks the error raised on a machine without CUDA")
def test_cuda_requested_without_cuda_is_a_clear_error(tmp_path):
    save_checkpoint(tmp_path / "m.pt", _trained_looking_net(), SPEC)
    with pytest.raises(ValueError, match="CUDA is not available"):
        load_model(tmp_path / "m.pt", device="cuda")


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device (run on the GPU machine)")
def test_loads_on_gpu(tmp_path):
    net = _trained_looking_net()
    save_checkpoint(tmp_path / "m.pt", net, SPEC)
    loaded = load_model(tmp_path / "m.pt", device="cuda")
    assert next(loaded.net.parameters()).is_cuda
    desc, _ = loaded.encode(_ranges())
    desc_cpu, _ = load_model(tmp_path / "m.pt").encode(_ranges())
    np.testing.assert_allclose(desc, desc_cpu, atol=1e-4)
