"""OverlapTransformer-style baseline (Ma et al., RA-L 2022), written from that paper's description.

Differences from CCTNet, which are exactly what the CCTNet ablation compares against:
single-column kernels (K_w = 1, so no padding along W is needed and no ring is formed), a vanilla
transformer encoder layer (no channel/spatial attention), the transformer input concatenated with its
output and fused by a 1x1 convolution, then the same NetVLAD + MLP head. It reuses CCTNetConfig
(``arch="overlap_transformer"``); ``circular`` and ``rtm`` have no effect here.
"""

from __future__ import annotations

import torch
from torch import nn

from model.layers import build_ccm, check_input, transformer_layer
from model.net_config import CCTNetConfig
from model.netvlad import DescriptorHead


class OverlapTransformerNet(nn.Module):
    """``forward_features: [B, 1, H, W] -> [B, d_model, W]`` (yaw-equivariant), ``forward -> [B, D]``."""

    def __init__(self, config: CCTNetConfig) -> None:
        super().__init__()
        self.config = config
        self.ccm = build_ccm(config, single_column=True)
        self.proj = nn.Conv1d(config.ccm_channels[-1], config.d_model, kernel_size=1)
        self.encoder = transformer_layer(config)
        self.fuse = nn.Conv1d(2 * config.d_model, config.d_model, kernel_size=1)
        self.head = DescriptorHead(config.d_model, config.netvlad_clusters, config.descriptor_dim)

    def forward_features(self, x: torch.Tensor) -> torch.Tensor:
        check_input(x, self.config.height)
        tokens = self.proj(self.ccm(x).squeeze(2))  # [B, d_model, W]
        attended = self.encoder(tokens.transpose(1, 2)).transpose(1, 2)
        return self.fuse(torch.cat([tokens, attended], dim=1))

    def forward_head(self, features: torch.Tensor) -> torch.Tensor:
        return self.head(features)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.forward_head(self.forward_features(x))
