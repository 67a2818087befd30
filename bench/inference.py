"""Faster CPU inference for CCTNet: eager PyTorch against inference_mode, channels_last, folded BatchNorm,
TorchScript, torch.compile, ONNX Runtime (fp32 and dynamic int8) and dynamic int8 quantisation of the
linear layers.

Usage::

    python -m bench.inference --batches 1 8 --threads 1 2 --checkpoint model/weights/cctnet.pt

Each variant returns what the service needs from the encoder, the descriptor *and* the column features
(yaw estimation), from the same range images.  A variant passes when every descriptor is within cosine
``MIN_COSINE`` of the fp32 eager reference on simulated scans (the features' relative error is reported
too).  Timings interleave the variants round by round so that a change of the machine's load (a training
run shares the cores) hits all of them alike; the table reports the median ms per scan and the speed-up
against eager ``torch.no_grad`` measured in the same run.
"""

from __future__ import annotations

import argparse
import contextlib
import copy
import os
import tempfile
import time
import warnings
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from bench.common import format_table, sim_scans, write_result

MIN_COSINE = 0.999  # acceptance threshold of a faster variant (issue 6)
DEFAULT_BATCHES = (1, 8)
DEFAULT_THREADS = (2,)
DEFAULT_ROUNDS = 5
DEFAULT_SCANS = 16
DEFAULT_CHECKPOINT = Path(__file__).resolve().parent.parent / "model" / "weights" / "cctnet.pt"
ALL_VARIANTS = ("eager_no_grad", "inference_mode", "channels_last", "fold_bn", "torchscript",
                "torch_compile", "onnxruntime", "onnxruntime_int8", "torch_int8_linear")
BASELINE = "eager_no_grad"

Runner = Callable[[Any], tuple[np.ndarray, np.ndarray]]  # x [B,1,H,W] tensor -> (desc [B,D], feat [B,C,W])


@dataclass
class Variant:
    name: str
    run: Runner
    setup_s: float
    note: str = ""


def _both(net: Any) -> Any:
    """``nn.Module`` returning (descriptors, column features), the pair the service encoder needs."""
    from model.onnx_encoder import both_outputs

    return both_outputs(net)


def _torch_runner(module: Any, grad_mode: str = "inference",
                  prepare: Callable[[Any], Any] | None = None) -> Runner:
    import torch

    ctx = torch.inference_mode if grad_mode == "inference" else torch.no_grad

    def run(x: Any) -> tuple[np.ndarray, np.ndarray]:
        with ctx():
            d, f = module(prepare(x) if prepare is not None else x)
        return d.float().numpy(), f.float().contiguous().numpy()

    return run


def fold_batchnorm(net: Any) -> Any:
    """A copy of ``net`` with each eval-mode BatchNorm folded into the convolution before it."""
    from torch import nn
    from torch.nn.utils.fusion import fuse_conv_bn_eval

    from model.layers import ConvBlock

    out = copy.deepcopy(net).eval()
    for module in out.modules():
        if isinstance(module, ConvBlock):
            module.conv.conv = fuse_conv_bn_eval(module.conv.conv, module.norm)
            module.norm = nn.Identity()
    return out


def _quantised_linear(net: Any) -> tuple[Any, str]:
    """Dynamic int8 quantisation of the plain ``nn.Linear`` layers (head MLP, transformer FFN)."""
    import torch

    names = {n for n, m in net.named_modules() if type(m) is torch.nn.Linear}
    q = torch.ao.quantization.quantize_dynamic(copy.deepcopy(net), names, dtype=torch.qint8)
    return q, f"{len(names)} Linear layers int8 ({', '.join(sorted(names))}); MHA fast path off"


@contextlib.contextmanager
def _mha_fastpath(enabled: bool):  # noqa: ANN202
    """The transformer fast path reads ``linear.weight`` as a tensor, which a quantised Linear lacks."""
    import torch

    before = torch.backends.mha.get_fastpath_enabled()
    torch.backends.mha.set_fastpath_enabled(enabled)
    try:
        yield
    finally:
        torch.backends.mha.set_fastpath_enabled(before)


def export_onnx(net: Any, height: int, width: int, path: Path) -> Path:
    """Export (descriptors, features) with a dynamic batch axis (model.onnx_encoder, the service's path)."""
    from model.onnx_encoder import export_onnx as export

    return export(net, height, width, path)


def _ort_runner(path: Path, threads: int) -> Runner:
    import onnxruntime as ort

    so = ort.SessionOptions()
    so.intra_op_num_threads = threads
    so.inter_op_num_threads = 1
    so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    session = ort.InferenceSession(str(path), so, providers=["CPUExecutionProvider"])

    def run(x: Any) -> tuple[np.ndarray, np.ndarray]:
        d, f = session.run(None, {"range": x.numpy()})
        return d, f

    return run


def build_variant(name: str, net: Any, threads: int, example: Any, workdir: Path) -> Variant:
    """Build one variant; ``example`` is a [B,1,H,W] batch used for tracing / compiling."""
    import torch

    t0 = time.perf_counter()
    note = ""
    both = _both(net)
    if name == "eager_no_grad":
        run = _torch_runner(both, grad_mode="no_grad")
    elif name == "inference_mode":
        run = _torch_runner(both)
    elif name == "channels_last":
        cl = copy.deepcopy(both).to(memory_format=torch.channels_last)
        run = _torch_runner(cl, prepare=lambda x: x.contiguous(memory_format=torch.channels_last))
    elif name == "fold_bn":
        run = _torch_runner(_both(fold_batchnorm(net)))
    elif name == "torchscript":
        with warnings.catch_warnings(), torch.no_grad():
            warnings.simplefilter("ignore")
            traced = torch.jit.trace(_both(fold_batchnorm(net)), example, check_trace=False)
            ts = torch.jit.optimize_for_inference(torch.jit.freeze(traced.eval()))
        run = _torch_runner(ts)
        note = "trace of the BN-folded net, frozen, optimize_for_inference"
    elif name == "torch_compile":
        compiled = torch.compile(_both(fold_batchnorm(net)), dynamic=False)
        inner_c = _torch_runner(compiled)

        def run(x: Any) -> tuple[np.ndarray, np.ndarray]:
            # the fused transformer kernel has no meta kernel inductor accepts; trace the composite path
            with _mha_fastpath(False):
                return inner_c(x)

        run(example)  # compile now, so setup_s holds the compile time
        note = "inductor, BN folded, MHA fast path off, compile time in setup_s (per batch size)"
    elif name in ("onnxruntime", "onnxruntime_int8"):
        fp32 = workdir / "cctnet.onnx"
        if not fp32.exists():
            export_onnx(net, example.shape[2], example.shape[3], fp32)
        path = fp32
        if name == "onnxruntime_int8":
            from onnxruntime.quantization import QuantType, quantize_dynamic

            path = workdir / "cctnet.int8.onnx"
            if not path.exists():
                quantize_dynamic(str(fp32), str(path), weight_type=QuantType.QInt8)
            note = "onnxruntime.quantization.quantize_dynamic (MatMul/Gemm weights int8)"
        run = _ort_runner(path, threads)
    elif name == "torch_int8_linear":
        q, note = _quantised_linear(net)
        inner = _torch_runner(_both(q))

        def run(x: Any) -> tuple[np.ndarray, np.ndarray]:
            with _mha_fastpath(False):
                return inner(x)
    else:
        raise ValueError(f"unknown variant {name!r}; known: {', '.join(ALL_VARIANTS)}")
    return Variant(name, run, time.perf_counter() - t0, note)


def cosine_rows(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-wise cosine similarity of two [B, D] arrays."""
    num = (a * b).sum(axis=1)
    den = np.linalg.norm(a, axis=1) * np.linalg.norm(b, axis=1)
    return num / np.maximum(den, np.finfo(np.float32).tiny)


def load_net(checkpoint: Path | None, seed: int) -> tuple[Any, str]:
    """The trained net when a checkpoint is given / shipped, else a seeded random full-size CCTNet."""
    import torch

    if checkpoint is not None and checkpoint.exists():
        from model.checkpoint import load_model

        loaded = load_model(checkpoint)
        return loaded.net.eval(), f"checkpoint {checkpoint} ({loaded.checksum[:12]})"
    from model.cctnet import CCTNetConfig, build_model

    torch.manual_seed(seed)
    return build_model(CCTNetConfig()).eval(), f"random init (seed {seed}), default CCTNetConfig"


def prepare_scans(net: Any, n_scans: int, seed: int) -> Any:
    """Simulated 64-beam scans projected to the net's geometry and prepared as network input."""
    from bench.common import sim_spec
    from model.cctnet import prepare_input
    from model.range_image import project

    spec = sim_spec()
    cfg = net.config
    if spec.shape != (cfg.height, cfg.width):
        spec = spec.__class__(**{**spec.to_dict(), "beams": cfg.height, "width": cfg.width})
    images = np.stack([project(p, spec).range for p in sim_scans(n_scans, seed)])
    return prepare_input(images, cfg.range_scale)


def run(batches: tuple[int, ...] = DEFAULT_BATCHES, threads: tuple[int, ...] = DEFAULT_THREADS,
        variants: tuple[str, ...] = ALL_VARIANTS, rounds: int = DEFAULT_ROUNDS, n_scans: int = DEFAULT_SCANS,
        checkpoint: Path | None = DEFAULT_CHECKPOINT, net: Any = None, seed: int = 0,
        inputs: Any = None, out: Path | None = None) -> dict[str, Any]:
    """Time and check every variant; returns the result document (also written as JSON).

    Args:
        net: a ready network (else loaded from ``checkpoint`` or seeded random).
        inputs: prepared network input [n, 1, H, W] (else ``n_scans`` simulated scans).
    """
    import torch

    if BASELINE not in variants:
        variants = (BASELINE, *variants)
    model_note = "given net"
    if net is None:
        net, model_note = load_net(checkpoint, seed)
    x_all = prepare_scans(net, n_scans, seed) if inputs is None else inputs
    n_scans = int(x_all.shape[0])
    rows: list[dict[str, Any]] = []
    failures: dict[str, str] = {}
    with tempfile.TemporaryDirectory() as tmp:
        for n_threads in threads:
            torch.set_num_threads(n_threads)
            for batch in batches:
                idx = np.arange(max(batch, n_scans)) % n_scans
                chunks = [x_all[idx[i:i + batch]] for i in range(0, n_scans, batch)]
                built: dict[str, Variant] = {}
                for name in variants:
                    try:
                        built[name] = build_variant(name, net, n_threads, chunks[0], Path(tmp))
                    except Exception as exc:  # noqa: BLE001 - an optional backend failing is a result
                        failures[f"{name}@t{n_threads}b{batch}"] = f"{type(exc).__name__}: {exc}"[:500]
                ref = [built[BASELINE].run(c) for c in chunks]
                timings: dict[str, list[float]] = {name: [] for name in built}
                for v in built.values():
                    v.run(chunks[0])  # warm-up
                from tqdm import tqdm

                for _ in tqdm(range(rounds), desc=f"threads={n_threads} batch={batch}", leave=False):
                    for name, v in built.items():
                        t0 = time.perf_counter()
                        v.run(chunks[0])
                        timings[name].append((time.perf_counter() - t0) * 1e3 / batch)
                base_ms = float(np.median(timings[BASELINE]))
                for name, v in built.items():
                    outs = [v.run(c) for c in chunks]
                    cos = np.concatenate([cosine_rows(o[0], r[0]) for o, r in zip(outs, ref, strict=True)])
                    feat_err = max(float(np.abs(o[1] - r[1]).max() / (np.abs(r[1]).max() + 1e-12))
                                   for o, r in zip(outs, ref, strict=True))
                    ms = float(np.median(timings[name]))
                    rows.append({"threads": n_threads, "batch": batch, "variant": name,
                                 "ms_per_scan": ms, "speedup": base_ms / ms,
                                 "min_cos": float(cos.min()), "feat_rel_err": feat_err,
                                 "passes": bool(cos.min() >= MIN_COSINE), "setup_s": v.setup_s,
                                 "loadavg_1m": os.getloadavg()[0], "note": v.note})
                print(format_table([r for r in rows if r["threads"] == n_threads and r["batch"] == batch],
                                   ["threads", "batch", "variant", "ms_per_scan", "speedup", "min_cos",
                                    "feat_rel_err", "passes", "setup_s", "loadavg_1m"]), flush=True)
    best = {}
    for r in rows:
        key = f"threads={r['threads']},batch={r['batch']}"
        if r["passes"] and (key not in best or r["ms_per_scan"] < best[key]["ms_per_scan"]):
            best[key] = {"variant": r["variant"], "ms_per_scan": r["ms_per_scan"], "speedup": r["speedup"]}
    doc = {"config": {"batches": list(batches), "threads": list(threads), "rounds": rounds,
                      "scans": n_scans, "inputs": "simulated scans" if inputs is None else "given",
                      "min_cosine": MIN_COSINE, "model": model_note,
                      "net_config": net.config.to_dict(), "baseline": BASELINE},
           "rows": rows, "best_passing": best, "failures": failures}
    path = write_result("inference", doc, out)
    for k, msg in failures.items():
        print(f"FAILED {k}: {msg}")
    print(f"best passing: {best}\nwrote {path}")
    return doc


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--batches", type=int, nargs="+", default=list(DEFAULT_BATCHES))
    p.add_argument("--threads", type=int, nargs="+", default=list(DEFAULT_THREADS))
    p.add_argument("--variants", nargs="+", default=list(ALL_VARIANTS), choices=ALL_VARIANTS)
    p.add_argument("--rounds", type=int, default=DEFAULT_ROUNDS)
    p.add_argument("--scans", type=int, default=DEFAULT_SCANS)
    p.add_argument("--checkpoint", type=Path, default=DEFAULT_CHECKPOINT,
                   help="trained weights (a seeded random net when the file does not exist)")
    p.add_argument("--out", type=Path, default=None, help="JSON path (default bench/results/inference.json)")
    a = p.parse_args(argv)
    run(batches=tuple(a.batches), threads=tuple(a.threads), variants=tuple(a.variants), rounds=a.rounds,
        n_scans=a.scans, checkpoint=a.checkpoint, out=a.out)


if __name__ == "__main__":
    main()
