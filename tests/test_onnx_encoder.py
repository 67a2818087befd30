"""The ONNX Runtime encoder gives the descriptors and features of the PyTorch one, in the service too."""

import numpy as np
import pytest
from fastapi.testclient import TestClient

from model.checkpoint import load_model
from service.app import create_app
from service.config import Settings
from tests.service_util import make_checkpoint, synthetic_scan


@pytest.mark.parametrize(("position_bias", "spectrum_bins"), [(False, 0), (True, 0), (False, 4)])
def test_onnx_encoder_matches_torch(tmp_path, position_bias, spectrum_bins):
    from model.onnx_encoder import OnnxEncoder

    loaded = load_model(make_checkpoint(tmp_path / "m.pt", position_bias=position_bias,
                                        spectrum_bins=spectrum_bins))
    images = np.random.default_rng(0).uniform(-1, 40, (3, *loaded.spec.shape)).astype(np.float32)
    d_torch, f_torch = loaded.encode(images)
    d_onnx, f_onnx = OnnxEncoder(loaded).encode(images)
    assert d_onnx.shape == d_torch.shape and f_onnx.shape == f_torch.shape
    np.testing.assert_allclose(d_onnx, d_torch, atol=1e-4)
    np.testing.assert_allclose(f_onnx, f_torch, rtol=1e-3, atol=1e-4)
    assert OnnxEncoder(loaded).encode(images[:0])[0].shape == (0, d_torch.shape[1])
    with pytest.raises(ValueError, match="expected range images"):
        OnnxEncoder(loaded).encode(images[:, :-1])


def test_service_answers_the_same_with_either_backend(tmp_path):
    model_path = make_checkpoint(tmp_path / "m.pt")
    answers = {}
    for backend in ("torch", "onnx"):
        settings = Settings(data_dir=tmp_path / backend, model_path=model_path, auth_enabled=False,
                            encoder_backend=backend)
        with TestClient(create_app(settings)) as client:
            assert client.post("/v1/descriptors", content=synthetic_scan(3).tobytes(),
                               headers={"content-type": "application/octet-stream"}).status_code == 200
            r = client.post("/v1/descriptors", content=synthetic_scan(3).tobytes(),
                            headers={"content-type": "application/octet-stream"})
            answers[backend] = np.array(r.json()["descriptor"])
    np.testing.assert_allclose(answers["onnx"], answers["torch"], atol=1e-4)


@pytest.mark.parametrize(("arena", "pattern"), [(False, True), (True, False), (False, False)])
def test_onnx_encoder_outputs_identical_whatever_the_memory_options(tmp_path, arena, pattern):
    from model.onnx_encoder import OnnxEncoder

    loaded = load_model(make_checkpoint(tmp_path / "m.pt"))
    with_arena = OnnxEncoder(loaded, memory_arena=True, memory_pattern=True)
    without = OnnxEncoder(loaded, memory_arena=arena, memory_pattern=pattern)
    options = without._session.get_session_options()
    assert options.enable_cpu_mem_arena is arena and options.enable_mem_pattern is pattern
    rng = np.random.default_rng(1)
    for batch in (1, 4, 2, 4, 3):  # new and repeated batch shapes, as the service's micro-batches come
        images = rng.uniform(-1, 40, (batch, *loaded.spec.shape)).astype(np.float32)
        d_on, f_on = with_arena.encode(images)
        d_off, f_off = without.encode(images)
        np.testing.assert_array_equal(d_off, d_on)
        np.testing.assert_array_equal(f_off, f_on)


def test_service_passes_the_onnx_memory_arena_setting(tmp_path, monkeypatch):
    monkeypatch.delenv("CCTNET_ONNX_MEMORY_ARENA", raising=False)
    assert Settings().onnx_memory_arena is False  # the default: resident memory stays flat (reliability.md)
    monkeypatch.setenv("CCTNET_ONNX_MEMORY_ARENA", "true")
    assert Settings().onnx_memory_arena is True
    monkeypatch.setenv("CCTNET_ONNX_MEMORY_ARENA", "false")
    settings = Settings(data_dir=tmp_path / "d", model_path=make_checkpoint(tmp_path / "m.pt"),
                        auth_enabled=False, encoder_backend="onnx")
    assert settings.onnx_memory_arena is False
    with TestClient(create_app(settings)) as client:
        runner = client.app.state.service.encoder.model
        assert not runner._session.get_session_options().enable_cpu_mem_arena
    assert Settings(onnx_memory_arena=True).onnx_memory_arena
