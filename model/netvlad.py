"""NetVLAD pooling (Arandjelovic et al.) over the W column tokens, then an MLP to the descriptor (Eq. 8).

Pooling sums over tokens, so the result does not depend on their order: a column shift of the feature map
(a yaw rotation of the scan) leaves the descriptor unchanged.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

NORM_EPS: float = 1e-12
# Soft-assignment sharpness at initialisation (Arandjelovic et al., Sec. 3.2): logits 2a<x, c_k> - a|c_k|^2.
# With the default (tiny, random) assignment weights every token is spread evenly over all clusters, the
# residual sum collapses to -N/K * c_k and the descriptor barely depends on the input, so training starts
# from a flat loss surface.
INIT_ALPHA: float = 10.0


class NetVLAD(nn.Module):
    """Soft-assignment VLAD over a set of local features.

    Args:
        dim: feature dimension D of each token.
        clusters: number of cluster centres K.
    Input ``[B, D, N]`` (N tokens), output ``[B, K * D]``, intra-normalised per cluster then L2-normalised.
    """

    def __init__(self, dim: int, clusters: int) -> None:
        super().__init__()
        self.dim = dim
        self.clusters = clusters
        self.assign = nn.Conv1d(dim, clusters, kernel_size=1, bias=True)
        self.centroids = nn.Parameter(F.normalize(torch.randn(clusters, dim), dim=1))
        with torch.no_grad():
            self.assign.weight.copy_(2.0 * INIT_ALPHA * self.centroids.unsqueeze(-1))
            self.assign.bias.fill_(-INIT_ALPHA)  # -alpha * |c_k|^2 with unit-norm centroids

    @property
    def output_dim(self) -> int:
        return self.clusters * self.dim

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if x.ndim != 3 or x.shape[1] != self.dim:
            raise ValueError(f"expected [B, {self.dim}, N], got {tuple(x.shape)}")
        x = F.normalize(x, dim=1, eps=NORM_EPS)
        soft = torch.softmax(self.assign(x), dim=1)  # [B, K, N]
        vlad = torch.einsum("bkn,bdn->bkd", soft, x) - soft.sum(dim=2).unsqueeze(2) * self.centroids
        vlad = F.normalize(vlad, dim=2, eps=NORM_EPS)
        return F.normalize(vlad.flatten(1), dim=1, eps=NORM_EPS)


class DescriptorHead(nn.Module):
    """NetVLAD followed by a two-layer MLP and L2 normalisation: ``[B, D, W] -> [B, descriptor_dim]``."""

    def __init__(self, dim: int, clusters: int, descriptor_dim: int) -> None:
        super().__init__()
        self.netvlad = NetVLAD(dim, clusters)
        self.mlp = nn.Sequential(
            nn.Linear(self.netvlad.output_dim, descriptor_dim),
            nn.GELU(),
            nn.Linear(descriptor_dim, descriptor_dim),
        )
        # Zero biases at init: PyTorch's default bias is larger than the projection of a unit-norm
        # 16k-dim VLAD vector, which would make every initial descriptor the same bias direction.
        for layer in self.mlp:
            if isinstance(layer, nn.Linear):
                nn.init.zeros_(layer.bias)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return F.normalize(self.mlp(self.netvlad(x)), dim=1, eps=NORM_EPS)
