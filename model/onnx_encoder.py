"""ONNX Runtime encoder: the same (descriptors, column features) as ``LoadedModel.encode``, faster on CPU.

bench/inference.py measured it as the fastest exact CPU variant (1.3-2.2x over eager PyTorch on one
thread, cosine 1 - 1e-7 to the fp32 reference, docs/benchmarks.md section 2); the service's default
backend. Needs ``onnx`` and ``onnxruntime`` (core dependencies of the project).
"""

from __future__ import annotations

import tempfile
import warnings
from pathlib import Path
from typing import Any

import numpy as np

ONNX_OPSET: int = 17
INPUT_NAME = "range"
OUTPUT_NAMES = ("descriptor", "features")
_EXPORT_BATCH = 2  # any batch > 1: the batch axis is exported as dynamic


def both_outputs(net: Any) -> Any:
    """Wrap a network so that ``forward`` returns (descriptors, column features)."""
    from torch import nn

    class Both(nn.Module):
        def __init__(self, inner: nn.Module) -> None:
            super().__init__()
            self.inner = inner

        def forward(self, x):  # noqa: ANN001, ANN202 - traced/exported, keep it plain
            feat = self.inner.forward_features(x)
            return self.inner.forward_head(feat), feat

    return Both(net).eval()


def export_onnx(net: Any, height: int, width: int, path: Path) -> Path:
    """Export (descriptors, features) with a dynamic batch axis (TorchScript-based exporter)."""
    import torch

    x = torch.zeros(_EXPORT_BATCH, 1, height, width)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        torch.onnx.export(both_outputs(net), (x,), str(path), dynamo=False, input_names=[INPUT_NAME],
                          output_names=list(OUTPUT_NAMES), opset_version=ONNX_OPSET,
                          dynamic_axes={name: {0: "batch"} for name in (INPUT_NAME, *OUTPUT_NAMES)})
    return path


class OnnxEncoder:
    """``encode(range_images[B, H, W]) -> (descriptors[B, D], features[B, C, W])`` through ONNX Runtime.

    Args:
        model: a ``model.checkpoint.LoadedModel``; its network is exported once, at construction.
        threads: ONNX Runtime intra-op threads (the service's ``torch_threads`` setting; 0 = its default).
        memory_arena: ``SessionOptions.enable_cpu_mem_arena``: ONNX Runtime's CPU arena, which keeps the
            buffers of earlier runs for reuse and extends itself when a run needs more (the service's
            ``onnx_memory_arena`` setting). Off, every buffer goes back to the process allocator after a run;
            the outputs are the same.
        memory_pattern: ``SessionOptions.enable_mem_pattern``: plan and keep one allocation pattern per input
            shape seen (the service's ``onnx_memory_pattern`` setting); same outputs either way.
    """

    def __init__(self, model: Any, threads: int = 1, memory_arena: bool = True,
                 memory_pattern: bool = True) -> None:
        try:
            import onnxruntime as ort
        except ImportError as exc:  # pragma: no cover - depends on the installed extras
            raise RuntimeError("the onnx encoder needs onnx and onnxruntime (pip install onnx onnxruntime), "
                               "or set CCTNET_ENCODER_BACKEND=torch") from exc
        self.model = model
        self.spec = model.spec
        self.config = model.config
        self.name = model.name
        options = ort.SessionOptions()
        options.intra_op_num_threads = threads
        options.inter_op_num_threads = 1
        options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        options.enable_cpu_mem_arena = memory_arena
        options.enable_mem_pattern = memory_pattern
        with tempfile.TemporaryDirectory(prefix="cctnet-onnx-") as tmp:
            path = export_onnx(model.net.cpu(), model.spec.beams, model.spec.width, Path(tmp) / "cctnet.onnx")
            self._session = ort.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])

    def encode(self, range_images: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        from model.cctnet import prepare_input

        shape = tuple(range_images.shape)
        if len(shape) != 3 or shape[1:] != self.spec.shape:
            raise ValueError(f"expected range images [B, {self.spec.beams}, {self.spec.width}], got {shape}")
        if shape[0] == 0:
            return self.model.encode(range_images)
        x = prepare_input(range_images, self.config.range_scale).numpy()
        descriptors, features = self._session.run(list(OUTPUT_NAMES), {INPUT_NAME: x})
        return descriptors.astype(np.float32), features.astype(np.float32)
