"""CCTNet: Circular Convolution Module + Range Transformer Module + NetVLAD descriptor (paper Sec. III).

Data flow for a range image ``[B, 1, H, W]``:

1. **CCM** (Table 1): one 5x5, five 3x3 and three 1x3 circular convolutions, each followed by BatchNorm and
   ReLU. Horizontal stride 1 everywhere (width preserved, circular padding per Eq. 6); vertical strides are
   derived from H (``model.net_config.vertical_strides``) so that the output height is 1 for 64, 32 or 16
   beams (or any H).
2. **RTM**: the cascaded attention re-weighting of Eq. (7) on ``A_CCM`` -- channel attention (GAP, 1-D conv
   across channels, sigmoid), then spatial attention (channel mean+max, circular conv, sigmoid) -- followed by
   a 1x1 projection to ``d_model`` and one transformer encoder layer (multi-head self-attention + FFN) over
   the W column tokens, *without positional encoding* (``relative_position_bias`` adds a circular one that
   keeps the invariance: model/layers.py, ``CircularPositionBias``). The paper's Fig. 5 is not available; we
   put the re-weighting first because Eq. (7) applies ``F_RTM`` directly to ``A_CCM``, and self-attention
   after it so that the tokens attend over features in which movable-object responses are already damped.
   ``rtm=False`` (ablation) drops the re-weighting and keeps the plain transformer encoder layer.
3. **Global descriptor** (Eq. 8): NetVLAD over the W tokens + MLP + L2 normalisation; with
   ``azimuth_spectrum_bins`` the magnitudes of the tokens' DFT over azimuth are appended (model/spectrum.py).

Column-shift equivariance holds exactly in steps 1-2 (circular padding, shift-invariant pooling in the
attentions, self-attention without positions is permutation-equivariant, norms act per token or per
channel), and NetVLAD's sum over tokens (and the spectrum's magnitudes) make the descriptor yaw-invariant.
``forward_features`` returns the equivariant column features ``[B, d_model, W]`` used for yaw estimation
(model/yaw.py).
"""

from __future__ import annotations

import numpy as np
import torch
from torch import nn

from model.layers import (
    CircularPositionBias,
    RangeAttention,
    build_ccm,
    check_input,
    encode_with_bias,
    transformer_layer,
)
from model.net_config import ARCH_CCTNET, DEFAULT_RANGE_SCALE, CCTNetConfig
from model.netvlad import DescriptorHead
from model.spectrum import descriptor_with_spectrum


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
        self.position_bias = CircularPositionBias(config.width) if config.relative_position_bias else None

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = self.attention(x)
        tokens = self.proj(x.squeeze(2)).transpose(1, 2)  # [B, W, d_model]
        if self.position_bias is None:
            return self.encoder(tokens).transpose(1, 2)
        return encode_with_bias(self.encoder, tokens, self.position_bias(tokens.shape[1])).transpose(1, 2)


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
        """Column features ``[B, d_model, W]`` -> L2-normalised descriptors ``[B, output_dim]``."""
        descriptor = self.head(features)
        if not self.config.azimuth_spectrum_bins:
            return descriptor
        return descriptor_with_spectrum(descriptor, features, self.config.azimuth_spectrum_bins,
                                        self.config.azimuth_spectrum_weight)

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
