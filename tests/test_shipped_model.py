"""The checkpoint the service and the demo load by default: loads, has its provenance, behaves."""

from pathlib import Path

import numpy as np
import pytest

from model.checkpoint import load_model

SHIPPED = Path(__file__).resolve().parents[1] / "model" / "weights" / "cctnet.pt"
MAX_BYTES = 40 * 1024 * 1024  # the limit for the committed checkpoint


@pytest.fixture(scope="module")
def shipped():
    return load_model(SHIPPED)


def _scans(spec, n: int) -> np.ndarray:
    rng = np.random.default_rng(0)
    images = rng.uniform(2.0, 60.0, (n, *spec.shape)).astype(np.float32)
    if n > 1:  # the second scan is a different kind of scene: an open field, each row at one range
        images[1] = np.linspace(60.0, 2.0, spec.beams, dtype=np.float32)[:, None]
    images[:, :4] = -1.0  # a few empty rows, as a real scan has
    return images


def test_shipped_checkpoint_is_the_trained_hdl64e_model(shipped) -> None:
    assert SHIPPED.stat().st_size <= MAX_BYTES
    assert shipped.spec.shape == (64, 900) and shipped.config.descriptor_dim == 256
    meta = shipped.meta
    assert meta["steps"] > 0 and meta["train_data"] and meta["val_data"]
    for key in ("val_metrics", "test_metrics"):
        assert 0.0 < meta[key]["val_recall_at_1" if key == "val_metrics" else "recall_at_1"] <= 1.0


def test_shipped_descriptors_are_unit_and_yaw_invariant(shipped) -> None:
    images = _scans(shipped.spec, 2)
    desc, features = shipped.encode(images)
    np.testing.assert_allclose(np.linalg.norm(desc, axis=1), 1.0, atol=1e-5)
    rolled, _ = shipped.encode(np.roll(images, 217, axis=2))
    assert float((desc * rolled).sum(1).min()) > 1.0 - 1e-4
    assert features.shape == (2, shipped.config.d_model, shipped.spec.width)
    # different scenes, different descriptors (two noise images are one "place" to a trained net:
    # a trained model can give them cosine 0.9999)
    assert float(desc[0] @ desc[1]) < 1.0 - 1e-4


def test_onnx_backend_matches_the_shipped_model(shipped) -> None:
    from model.onnx_encoder import OnnxEncoder

    images = _scans(shipped.spec, 3)
    reference, _ = shipped.encode(images)
    onnx, _ = OnnxEncoder(shipped).encode(images)
    assert float((reference * onnx).sum(1).min()) > 0.999
