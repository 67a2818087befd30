"""The checkpoint file format and the loaded-model wrapper the service and the evaluation use.

One ``torch.save`` file holding a plain dict (loadable with ``weights_only=True``, so no pickled code runs)::

    format          "cctnet-checkpoint"
    format_version  FORMAT_VERSION
    config          CCTNetConfig.to_dict()
    spec            LidarSpec.to_dict() of the range images the model was trained on
    meta            training metadata (free JSON-like dict: name, version, epochs, metrics, ...)
    weights_dtype   "float32" or "float16" (fp16 storage halves the file; weights are float32 once loaded)
    state_dict      the network weights

``load_model`` refuses a file that is missing, unreadable, of another format or version, whose config or
spec does not parse, whose config disagrees with the spec, or whose weights do not fit the config, each
time with a ``CheckpointError`` naming the file and the reason.
"""

from __future__ import annotations

import hashlib
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from model.cctnet import CCTNetConfig, build_model, prepare_input
from model.range_image import LidarSpec

FORMAT_NAME = "cctnet-checkpoint"
FORMAT_VERSION = 1
_REQUIRED_KEYS = ("format", "format_version", "config", "spec", "meta", "weights_dtype", "state_dict")
_HASH_CHUNK = 1 << 20
_VERSION_HASH_CHARS = 12
ENCODE_CHUNK = 16  # scans per forward pass in encode: bounds the W x W attention memory of big batches


class CheckpointError(Exception):
    """A checkpoint file is missing, corrupt, of an unknown format, or does not match its config/spec."""


def file_sha256(path: str | os.PathLike[str]) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as fh:
        for chunk in iter(lambda: fh.read(_HASH_CHUNK), b""):
            digest.update(chunk)
    return digest.hexdigest()


def save_checkpoint(
    path: str | os.PathLike[str],
    net: nn.Module,
    spec: LidarSpec,
    meta: dict[str, Any] | None = None,
    half: bool = False,
) -> str:
    """Write ``net`` (which must carry a ``.config: CCTNetConfig``) atomically; returns the file's sha256.

    Args:
        half: store floating-point weights as float16 (they are cast back to float32 on load).
    """
    config = getattr(net, "config", None)
    if not isinstance(config, CCTNetConfig):
        raise TypeError("net must have a .config of type CCTNetConfig (build it with build_model)")
    if (config.height, config.width) != spec.shape:
        raise ValueError(f"model geometry {config.height}x{config.width} does not match spec {spec.shape}")
    state = {}
    for key, value in net.state_dict().items():
        value = value.detach().cpu()
        state[key] = value.half() if half and value.is_floating_point() else value.clone()
    payload = {
        "format": FORMAT_NAME,
        "format_version": FORMAT_VERSION,
        "config": config.to_dict(),
        "spec": spec.to_dict(),
        "meta": dict(meta or {}),
        "weights_dtype": "float16" if half else "float32",
        "state_dict": state,
    }
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    torch.save(payload, tmp)
    os.replace(tmp, path)
    return file_sha256(path)


@dataclass
class LoadedModel:
    """A network in eval mode with everything needed to use it consistently.

    Attributes:
        name: ``meta["name"]`` or the file stem.
        version: ``meta["version"]`` or the first 12 hex digits of the checksum (identifies the weights).
        checksum: sha256 of the checkpoint file.
    """

    net: nn.Module
    config: CCTNetConfig
    spec: LidarSpec
    meta: dict[str, Any]
    checksum: str
    name: str
    version: str
    device: torch.device = field(default_factory=lambda: torch.device("cpu"))

    def encode(self, range_images: np.ndarray | torch.Tensor) -> tuple[np.ndarray, np.ndarray]:
        """Range images ``[B, H, W]`` (metres, -1 empty) -> (descriptors ``[B, D]``, column features
        ``[B, C, W]``), both float32 numpy arrays."""
        shape = tuple(range_images.shape)
        if len(shape) != 3 or shape[1:] != self.spec.shape:
            raise ValueError(f"expected range images [B, {self.spec.beams}, {self.spec.width}], got {shape}")
        if shape[0] == 0:
            return (
                np.zeros((0, self.config.output_dim), dtype=np.float32),
                np.zeros((0, self.config.d_model, self.spec.width), dtype=np.float32),
            )
        descriptors, features = [], []
        with torch.inference_mode():
            for start in range(0, shape[0], ENCODE_CHUNK):
                chunk = range_images[start : start + ENCODE_CHUNK]
                x = prepare_input(chunk, self.config.range_scale).to(self.device)
                feats = self.net.forward_features(x)
                descriptors.append(self.net.forward_head(feats).float().cpu().numpy())
                features.append(feats.float().cpu().numpy())
        return np.concatenate(descriptors), np.concatenate(features)


def _fail(path: Path, reason: str) -> CheckpointError:
    return CheckpointError(f"checkpoint {path}: {reason}")


def load_model(path: str | os.PathLike[str], device: str | torch.device = "cpu") -> LoadedModel:
    """Load a checkpoint written by ``save_checkpoint`` onto ``device`` (weights mapped there directly)."""
    path = Path(path)
    device = torch.device(device)
    if device.type == "cuda" and not torch.cuda.is_available():
        raise ValueError(f"device {device} requested but CUDA is not available")
    if not path.is_file():
        raise _fail(path, "file not found")
    checksum = file_sha256(path)
    try:
        payload = torch.load(path, map_location=device, weights_only=True)
    except Exception as exc:  # torch raises many types for a truncated or foreign file
        raise _fail(path, f"unreadable or corrupt ({type(exc).__name__}: {exc})") from exc
    if not isinstance(payload, dict) or payload.get("format") != FORMAT_NAME:
        raise _fail(path, f"not a {FORMAT_NAME} file")
    if payload.get("format_version") != FORMAT_VERSION:
        found = payload.get("format_version")
        raise _fail(path, f"format version {found!r}, this code reads {FORMAT_VERSION}")
    missing = [k for k in _REQUIRED_KEYS if k not in payload]
    if missing:
        raise _fail(path, f"missing fields {missing}")
    try:
        config = CCTNetConfig.from_dict(payload["config"])
        spec = LidarSpec.from_dict(payload["spec"])
    except (TypeError, ValueError) as exc:
        raise _fail(path, f"invalid config or spec ({exc})") from exc
    if (config.height, config.width) != spec.shape:
        raise _fail(path, f"config geometry {config.height}x{config.width} does not match spec {spec.shape}")
    net = build_model(config)
    state = {k: (v.float() if v.is_floating_point() else v) for k, v in payload["state_dict"].items()}
    try:
        net.load_state_dict(state, strict=True)
    except RuntimeError as exc:
        raise _fail(path, f"weights do not match the config ({exc})") from exc
    net.to(device).eval()
    meta = dict(payload["meta"])
    return LoadedModel(
        net=net,
        config=config,
        spec=spec,
        meta=meta,
        checksum=checksum,
        name=str(meta.get("name", path.stem)),
        version=str(meta.get("version", checksum[:_VERSION_HASH_CHARS])),
        device=device,
    )
