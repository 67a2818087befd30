"""Helpers shared by the service tests: a tiny random-weight checkpoint and synthetic scans."""

from __future__ import annotations

import io
import math
import tarfile
from pathlib import Path

import numpy as np

from model.range_image import LidarSpec

TINY_SPEC = LidarSpec("tiny-16", beams=16, width=64, fov_up_deg=10.0, fov_down_deg=20.0, max_range=60.0)
TINY_GEOMETRY = TINY_SPEC.to_dict()


def make_checkpoint(path: Path, seed: int = 0, position_bias: bool = False, spectrum_bins: int = 0) -> Path:
    """A tiny CCTNet (16x64 input) with random weights; encodes a batch in milliseconds on a CPU.
    ``position_bias``: with the circular position bias, its table random (not the zero it starts at).
    ``spectrum_bins``: the descriptor has the azimuth spectrum of that many bins appended (weight 3)."""
    import torch

    from model.cctnet import CCTNetConfig, build_model
    from model.checkpoint import save_checkpoint

    torch.manual_seed(seed)
    cfg = CCTNetConfig(height=TINY_SPEC.beams, width=TINY_SPEC.width,
                       ccm_channels=(4, 4, 8, 8, 8, 8, 8, 8, 8), d_model=16, heads=2, ffn_dim=32,
                       netvlad_clusters=8, descriptor_dim=32, relative_position_bias=position_bias,
                       azimuth_spectrum_bins=spectrum_bins, azimuth_spectrum_weight=3.0)
    net = build_model(cfg)
    with torch.no_grad():
        if position_bias:
            net.rtm.position_bias.table.normal_(0.0, 2.0)
        # At init the CCM output is ~0.02 in magnitude and the projection's random bias drowns it, so every
        # scan would get the same descriptor (cos ~ 1 - 1e-7). Without the bias, scans stay distinguishable.
        net.rtm.proj.bias.zero_()
    save_checkpoint(path, net, TINY_SPEC, {"name": "tiny-test", "version": f"seed{seed}"})
    return path


def synthetic_scan(seed: int, n: int = 3000, spec: LidarSpec = TINY_SPEC) -> np.ndarray:
    """A random 'place': ranges vary smoothly with azimuth (walls at seed-dependent distances)."""
    rng = np.random.default_rng(seed)
    az = rng.uniform(-math.pi, math.pi, n)
    el = np.radians(rng.uniform(-spec.fov_down_deg + 0.5, spec.fov_up_deg - 0.5, n))
    harmonics = rng.normal(0, 1, (6, 2))
    base = 20 + 3 * sum(h[0] * np.cos((k + 1) * az) + h[1] * np.sin((k + 1) * az)
                        for k, h in enumerate(harmonics))
    r = np.clip(base + rng.normal(0, 0.2, n), 2.0, spec.max_range - 1)
    pts = np.stack([r * np.cos(el) * np.cos(az), r * np.cos(el) * np.sin(az), r * np.sin(el),
                    rng.uniform(0, 1, n)], axis=1)
    return pts.astype(np.float32)


def rotate_z(points: np.ndarray, deg: float) -> np.ndarray:
    c, s = math.cos(math.radians(deg)), math.sin(math.radians(deg))
    out = points.copy()
    out[:, 0] = c * points[:, 0] - s * points[:, 1]
    out[:, 1] = s * points[:, 0] + c * points[:, 1]
    return out


def pose_at(x: float, y: float, yaw_deg: float = 0.0) -> dict:
    half = math.radians(yaw_deg) / 2
    return {"position": [x, y, 0.0], "quaternion": [0.0, 0.0, math.sin(half), math.cos(half)]}


def scan_files(points: np.ndarray, name: str = "scan.bin") -> dict:
    return {"scan": (name, np.ascontiguousarray(points, dtype="<f4").tobytes())}


def meta_form(**meta: object) -> dict:
    import json

    return {"meta": json.dumps(meta)}


def tar_gz(members: dict[str, bytes]) -> bytes:
    """A gzipped tar of regular files, name -> contents, in the given order (hand-made snapshot archives)."""
    buf = io.BytesIO()
    with tarfile.open(fileobj=buf, mode="w:gz") as tar:
        for name, data in members.items():
            info = tarfile.TarInfo(name)
            info.size = len(data)
            tar.addfile(info, io.BytesIO(data))
    return buf.getvalue()
