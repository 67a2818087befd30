"""CCTNet: Circular Convolution Module + Range Transformer Module + NetVLAD descriptor (paper Sec. III).

Data flow for a range image ``[B, 1, H, W]``:

1. **CCM** (Table 1): one 5x5, five 3x3 and three 1x3 circular convolutions, each followed by BatchNorm and
   ReLU. Horizontal stride 1 everywhere (width preserved, circular padding per Eq. 6); vertical strides are
   derived from H (``vertical_strides``) so that the output height is 1 for 64, 32 or 16 beams (or any H).
2. **RTM**: the cascaded attention re-weighting of Eq. (7) on ``A_CCM`` -- channel attention (GAP, 1-D conv
   across channels, sigmoid), then spatial attention (channel mean+max, circular conv, sigmoid) -- followed by
   a 1x1 projection to ``d_model`` and one transformer encoder layer (multi-head self-attention + FFN) over
   the W column tokens, *without positional encoding*. The paper's Fig. 5 is not available; we put the
   re-weighting first because Eq. (7) applies ``F_RTM`` directly to ``A_CCM``, and self-attention after it
   so that the tokens attend over features in which movable-object responses are already damped.
   ``rtm=False`` (ablation) drops the re-weighting and keeps the plain transformer encoder layer.
3. **Global descriptor** (Eq. 8): NetVLAD over the W tokens + MLP + L2 normalisation.

Column-shift equivariance holds exactly in steps 1-2 (circular padding, shift-invariant pooling in the
attentions, self-attention without positions is permutation-equivariant, norms act per token or per
channel), and NetVLAD's sum over tokens makes the descriptor yaw-invariant. ``forward_features`` returns
the equivariant column features ``[B, d_model, W]`` used for yaw estimation (model/yaw.py).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields
from typing import Any

import numpy as np
import torch
from torch import nn

from model.layers import ConvBlock, RangeAttention
from model.netvlad import DescriptorHead

ARCH_CCTNET = "cctnet"
ARCH_OVERLAP_TRANSFORMER = "overlap_transformer"
ARCHS = (ARCH_CCTNET, ARCH_OVERLAP_TRANSFORMER)

# Table 1 of the paper: (kernel (K_h, K_w), occurrences). Horizontal stride is always 1.
CCM_LAYOUT: tuple[tuple[tuple[int, int], int], ...] = (((5, 5), 1), ((3, 3), 5), ((1, 3), 3))
CCM_DEPTH: int = sum(n for _, n in CCM_LAYOUT)  # 9 convolutions
CCM_REDUCING: int = 6  # the 5x5 and 3x3 layers may stride vertically; the 1x3 layers never do
HALVING_STRIDE: int = 2  # vertical stride of a reducing layer (Table 1: stride 2x1)

DEFAULT_RANGE_SCALE: float = 50.0  # metres mapped to 1.0 at the network input


@dataclass(frozen=True)
class CCTNetConfig:
    """Hyperparameters of CCTNet (and of the OverlapTransformer-style baseline, ``arch``).

    Args:
        arch: "cctnet" or "overlap_transformer" (see ``build_model``).
        height, width: range image geometry (beams x columns) the model was built for.
        circular: CCM on (circular padding) or off (same kernels, zero padding).
        rtm: RTM attention re-weighting on, or off (plain transformer encoder layer only).
        ccm_channels: output channels of the 9 CCM convolutions (Table 1 order).
        d_model, heads, ffn_dim, dropout: the transformer encoder layer over column tokens.
        netvlad_clusters: NetVLAD cluster count K.
        descriptor_dim: global descriptor size.
        spatial_kernel: width of the spatial-attention convolution (odd).
        range_scale: metres that map to 1.0 in ``prepare_input``.
    """

    arch: str = ARCH_CCTNET
    height: int = 64
    width: int = 900
    circular: bool = True
    rtm: bool = True
    ccm_channels: tuple[int, ...] = (16, 32, 64, 64, 128, 128, 128, 128, 128)
    d_model: int = 256
    heads: int = 4
    ffn_dim: int = 512
    dropout: float = 0.0  # dropout on the W x W attention map costs ~45 % of a CPU training step
    netvlad_clusters: int = 64
    descriptor_dim: int = 256
    spatial_kernel: int = 7
    range_scale: float = DEFAULT_RANGE_SCALE

    def __post_init__(self) -> None:
        object.__setattr__(self, "ccm_channels", tuple(int(c) for c in self.ccm_channels))
        if self.arch not in ARCHS:
            raise ValueError(f"unknown arch {self.arch!r}; known: {', '.join(ARCHS)}")
        if self.height < 1 or self.width < 1:
            raise ValueError(f"height and width must be positive, got {self.height}x{self.width}")
        if len(self.ccm_channels) != CCM_DEPTH or min(self.ccm_channels) < 1:
            raise ValueError(f"ccm_channels needs {CCM_DEPTH} positive entries, got {self.ccm_channels}")
        if self.d_model < 1 or self.heads < 1 or self.d_model % self.heads != 0:
            raise ValueError(f"d_model ({self.d_model}) must be a positive multiple of heads ({self.heads})")
        if self.ffn_dim < 1 or self.netvlad_clusters < 1 or self.descriptor_dim < 1:
            raise ValueError("ffn_dim, netvlad_clusters and descriptor_dim must be positive")
        if not 0.0 <= self.dropout < 1.0:
            raise ValueError(f"dropout must be in [0, 1), got {self.dropout}")
        if self.spatial_kernel < 1 or self.spatial_kernel % 2 == 0:
            raise ValueError(f"spatial_kernel must be a positive odd number, got {self.spatial_kernel}")
        if self.range_scale <= 0:
            raise ValueError(f"range_scale must be positive, got {self.range_scale}")

    def to_dict(self) -> dict[str, Any]:
        data = asdict(self)
        data["ccm_channels"] = list(self.ccm_channels)
        return data

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> CCTNetConfig:
        return cls(**known_fields(cls, data, "CCTNetConfig fields"))


def known_fields(cls: type, data: dict[str, Any], what: str) -> dict[str, Any]:
    """``data`` unchanged if every key is a field of the dataclass ``cls``, else a ValueError naming them."""
    unknown = set(data) - {f.name for f in fields(cls)}
    if unknown:
        raise ValueError(f"unknown {what}: {sorted(unknown)}")
    return data


def vertical_strides(height: int) -> tuple[int, ...]:
    """Vertical strides of the 9 CCM layers so that an input of ``height`` rows ends with 1 row.

    Each stride-s layer maps h rows to ceil(h / s) (kernel K_h, zero padding K_h // 2), so we need
    ceil(log2 H) halvings: 64 -> six stride-2 layers, 32 -> five, 16 -> four (the rest stride 1). Taller
    images (e.g. 128 beams) put the extra reduction into the first (5x5) layer.
    """
    if height < 1:
        raise ValueError(f"height must be positive, got {height}")
    halvings = math.ceil(math.log2(height)) if height > 1 else 0
    if halvings <= CCM_REDUCING:
        strides = [HALVING_STRIDE] * halvings + [1] * (CCM_REDUCING - halvings)
    else:
        first = HALVING_STRIDE ** (halvings - CCM_REDUCING + 1)
        strides = [first] + [HALVING_STRIDE] * (CCM_REDUCING - 1)
    return tuple(strides) + (1,) * (CCM_DEPTH - CCM_REDUCING)


def ccm_kernels(single_column: bool = False) -> list[tuple[int, int]]:
    """The 9 kernel sizes of Table 1; ``single_column`` gives OverlapTransformer-style (K_h, 1) kernels."""
    kernels = [k for k, n in CCM_LAYOUT for _ in range(n)]
    return [(kh, 1) for kh, _ in kernels] if single_column else kernels


def build_ccm(config: CCTNetConfig, single_column: bool = False) -> nn.Sequential:
    """The convolution stack ``[B, 1, H, W] -> [B, ccm_channels[-1], 1, W]``."""
    blocks = []
    in_ch = 1
    for kernel, stride_h, out_ch in zip(
        ccm_kernels(single_column), vertical_strides(config.height), config.ccm_channels, strict=True
    ):
        blocks.append(ConvBlock(in_ch, out_ch, kernel, (stride_h, 1), circular=config.circular))
        in_ch = out_ch
    return nn.Sequential(*blocks)


def transformer_layer(config: CCTNetConfig) -> nn.TransformerEncoderLayer:
    """One post-norm transformer encoder layer over column tokens (no positional encoding anywhere)."""
    return nn.TransformerEncoderLayer(
        config.d_model, config.heads, config.ffn_dim, config.dropout, batch_first=True
    )


class RangeTransformer(nn.Module):
    """RTM: optional Eq. (7) re-weighting, 1x1 projection to d_model, self-attention over W tokens.

    ``[B, C, 1, W] -> [B, d_model, W]``.
    """

    def __init__(self, in_channels: int, config: CCTNetConfig) -> None:
        super().__init__()
        self.attention: nn.Module = (
            RangeAttention(in_channels, (1, config.spatial_kernel), circular=config.circular)
            if config.rtm
            else nn.Identity()
        )
        self.proj = nn.Conv1d(in_channels, config.d_model, kernel_size=1)
        self.encoder = transformer_layer(config)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = self.attention(x)
        tokens = self.proj(x.squeeze(2)).transpose(1, 2)  # [B, W, d_model]
        return self.encoder(tokens).transpose(1, 2)


def check_input(x: torch.Tensor, height: int) -> None:
    """Raise ValueError unless ``x`` is a network input ``[B, 1, height, W]``."""
    if x.ndim != 4 or x.shape[1] != 1 or x.shape[2] != height:
        raise ValueError(f"expected input [B, 1, {height}, W], got {tuple(x.shape)}")


class CCTNet(nn.Module):
    """The CCTNet place-recognition network; see the module docstring for the architecture."""

    def __init__(self, config: CCTNetConfig) -> None:
        super().__init__()
        self.config = config
        self.ccm = build_ccm(config)
        self.rtm = RangeTransformer(config.ccm_channels[-1], config)
        self.head = DescriptorHead(config.d_model, config.netvlad_clusters, config.descriptor_dim)

    def forward_features(self, x: torch.Tensor) -> torch.Tensor:
        """Yaw-equivariant column features: ``[B, 1, H, W] -> [B, d_model, W]``."""
        check_input(x, self.config.height)
        return self.rtm(self.ccm(x))

    def forward_head(self, features: torch.Tensor) -> torch.Tensor:
        """Column features ``[B, d_model, W]`` -> L2-normalised descriptors ``[B, descriptor_dim]``."""
        return self.head(features)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.forward_head(self.forward_features(x))


def build_model(config: CCTNetConfig) -> nn.Module:
    """CCTNet or the OverlapTransformer-style baseline, chosen by ``config.arch``."""
    if config.arch == ARCH_CCTNET:
        return CCTNet(config)
    from model.baselines.overlap_transformer import OverlapTransformerNet

    return OverlapTransformerNet(config)


def prepare_input(
    range_images: np.ndarray | torch.Tensor, scale: float = DEFAULT_RANGE_SCALE
) -> torch.Tensor:
    """Range images ``[B, H, W]`` in metres (empty pixels <= 0, e.g. -1) -> network input ``[B, 1, H, W]``.

    Empty and non-finite pixels become 0; valid ranges are divided by ``scale``.
    """
    x = torch.as_tensor(range_images, dtype=torch.float32)
    if x.ndim != 3:
        raise ValueError(f"expected range images [B, H, W], got shape {tuple(x.shape)}")
    valid = torch.isfinite(x) & (x > 0)
    x = torch.where(valid, x / scale, torch.zeros((), dtype=x.dtype, device=x.device))
    return x.unsqueeze(1)


def count_parameters(net: nn.Module) -> int:
    return sum(p.numel() for p in net.parameters())
