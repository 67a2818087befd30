"""Building blocks of CCTNet: circular convolution (Eq. 3-6) and the RTM attention re-weighting (Eq. 7), and
the pieces CCTNet and the OverlapTransformer-style baseline share (the CCM stack, the encoder layer, the
input check), so that neither network module depends on the other.

Every layer here is *column-shift equivariant* when ``circular=True``: rolling the input by k columns rolls
the output by k columns, exactly (horizontal strides are 1 in the network, so no column is ever dropped).

Tensor layout is ``[B, C, H, W]`` with W the azimuth (column) axis of the range image.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

from model.net_config import CCTNetConfig, ccm_kernels, vertical_strides

# ECA-Net's rule for the 1-D kernel across channels: k = |log2(C)/gamma + b/gamma|, rounded up to odd.
ECA_GAMMA: float = 2.0
ECA_BIAS: float = 1.0
ECA_MIN_KERNEL: int = 3


def circular_padding(kernel_w: int, stride_w: int, width: int) -> tuple[int, int]:
    """Horizontal padding (pad_left, pad_right) of a circular convolution, Eq. (4)-(6) of the paper.

    ``pad_w = max(K_w - S_w, 0)`` if ``w mod S_w == 0`` else ``max(K_w - (w mod S_w), 0)``;
    ``pad_left = floor(pad_w / 2)``, ``pad_right = pad_w - pad_left``. The output width is then
    ``ceil(w / S_w)`` (the "same" convolution width).
    """
    if kernel_w < 1 or stride_w < 1 or width < 1:
        raise ValueError(f"kernel_w, stride_w, width must be positive, got {kernel_w}, {stride_w}, {width}")
    remainder = width % stride_w
    pad_w = max(kernel_w - stride_w, 0) if remainder == 0 else max(kernel_w - remainder, 0)
    pad_left = pad_w // 2
    return pad_left, pad_w - pad_left


def wrap_columns(x: torch.Tensor, pad_left: int, pad_right: int) -> torch.Tensor:
    """Extend ``x[..., W]`` to the ring-shaped ``R_circ = [x[..., W-pl:], x, x[..., :pr]]`` of Eq. (3).

    Works for any padding, even wider than the image (the columns wrap around as many times as needed).
    """
    width = x.shape[-1]
    if pad_left == 0 and pad_right == 0:
        return x
    if pad_left <= width and pad_right <= width:  # the common case: one concatenation of slices
        return torch.cat([x[..., width - pad_left :], x, x[..., :pad_right]], dim=-1)
    index = torch.arange(-pad_left, width + pad_right, device=x.device) % width
    return x.index_select(-1, index)


class CircularConv2d(nn.Module):
    """2-D convolution that is circular along W (Eq. 3-6) and zero-padded along H.

    Args:
        in_channels, out_channels: channel counts.
        kernel_size: (K_h, K_w).
        stride: (S_h, S_w).
        pad_h: zero rows added above and below; default ``K_h // 2``.
        circular: True = wrap columns around (CCM); False = the same padding widths filled with zeros
            (the "CCM off" ablation: identical kernels, broken ring).
        bias: add a bias (switch off when a normalisation follows).
    """

    def __init__(
        self,
        in_channels: int,
        out_channels: int,
        kernel_size: tuple[int, int],
        stride: tuple[int, int] = (1, 1),
        pad_h: int | None = None,
        circular: bool = True,
        bias: bool = True,
    ) -> None:
        super().__init__()
        self.kernel_size = tuple(kernel_size)
        self.stride = tuple(stride)
        self.pad_h = self.kernel_size[0] // 2 if pad_h is None else pad_h
        self.circular = circular
        # vertical zero padding is left to the convolution itself; the horizontal one is done in forward
        self.conv = nn.Conv2d(
            in_channels, out_channels, self.kernel_size, self.stride, padding=(self.pad_h, 0), bias=bias
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if x.ndim != 4 or x.shape[1] != self.conv.in_channels:
            raise ValueError(f"expected [B, {self.conv.in_channels}, H, W], got {tuple(x.shape)}")
        pad_left, pad_right = circular_padding(self.kernel_size[1], self.stride[1], x.shape[-1])
        if self.circular:
            x = wrap_columns(x, pad_left, pad_right)
        elif pad_left or pad_right:
            x = F.pad(x, (pad_left, pad_right))
        return self.conv(x)

    def extra_repr(self) -> str:
        return f"pad_h={self.pad_h}, circular={self.circular}"


class ConvBlock(nn.Module):
    """CircularConv2d -> BatchNorm2d -> ReLU."""

    def __init__(
        self,
        in_channels: int,
        out_channels: int,
        kernel_size: tuple[int, int],
        stride: tuple[int, int],
        circular: bool = True,
    ) -> None:
        super().__init__()
        self.conv = CircularConv2d(
            in_channels, out_channels, kernel_size, stride, circular=circular, bias=False
        )
        self.norm = nn.BatchNorm2d(out_channels)
        self.act = nn.ReLU(inplace=True)
        # He initialisation keeps the activation scale through the 9-layer stack; PyTorch's default
        # (kaiming_uniform with a=sqrt(5)) shrinks it ~3x per layer, so an untrained net in eval mode
        # would output nearly the same descriptor for every scan.
        nn.init.kaiming_normal_(self.conv.conv.weight, mode="fan_in", nonlinearity="relu")

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.act(self.norm(self.conv(x)))


def eca_kernel_size(channels: int) -> int:
    """Odd 1-D kernel size for channel attention, adaptive to the channel count (ECA-Net)."""
    t = int(abs((math.log2(channels) + ECA_BIAS) / ECA_GAMMA))
    k = t if t % 2 == 1 else t + 1
    return max(k, ECA_MIN_KERNEL)


class ChannelAttention(nn.Module):
    """Global average pooling -> 1-D convolution across channels -> sigmoid; returns weights [B, C, 1, 1].

    Global pooling over H and W makes the weights invariant to column shifts.
    """

    def __init__(self, channels: int) -> None:
        super().__init__()
        k = eca_kernel_size(channels)
        self.conv = nn.Conv1d(1, 1, k, padding=k // 2, bias=False)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        pooled = x.mean(dim=(2, 3))  # [B, C]
        weights = torch.sigmoid(self.conv(pooled.unsqueeze(1)))  # [B, 1, C]
        return weights.squeeze(1)[:, :, None, None]


class SpatialAttention(nn.Module):
    """Channel-wise mean and max maps, concatenated -> circular conv -> sigmoid; returns weights [B, 1, H, W].

    The convolution wraps around the columns (CircularConv2d), so the weights roll with the input.

    Args:
        kernel_size: (K_h, K_w) of the 2 -> 1 convolution; the CCM output has H = 1, so (1, 7) by default.
        circular: as in CircularConv2d (the CCM-off ablation also breaks the ring here).
    """

    def __init__(self, kernel_size: tuple[int, int] = (1, 7), circular: bool = True) -> None:
        super().__init__()
        self.conv = CircularConv2d(2, 1, kernel_size, circular=circular, bias=False)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        maps = torch.cat([x.mean(dim=1, keepdim=True), x.amax(dim=1, keepdim=True)], dim=1)
        return torch.sigmoid(self.conv(maps))


class RangeAttention(nn.Module):
    """The cascaded attention of the RTM, Eq. (7): ``A_RTM = F_RTM(A_CCM) (x) A_CCM``.

    Channel attention first, then spatial attention computed on the channel-re-weighted map (CBAM order):
    ``A1 = w_c * A``, ``A_RTM = w_s(A1) * A1``, so ``F_RTM(A) = w_c * w_s`` broadcast over [C, H, W].
    """

    def __init__(
        self, channels: int, spatial_kernel: tuple[int, int] = (1, 7), circular: bool = True
    ) -> None:
        super().__init__()
        self.channel = ChannelAttention(channels)
        self.spatial = SpatialAttention(spatial_kernel, circular=circular)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if x.ndim != 4:
            raise ValueError(f"expected [B, C, H, W], got {tuple(x.shape)}")
        x = x * self.channel(x)
        return x * self.spatial(x)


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


class CircularPositionBias(nn.Module):
    """A learned additive attention bias by the circular column offset between two tokens.

    Without positions, self-attention over the W column tokens sees a bag of columns: what lies at 10 deg
    and at 170 deg from a column is the same to it, so the layout of a place around the sensor is lost.
    ``bias[i, j] = table[(j - i) mod W]`` depends on the offset alone, so rolling the tokens (a yaw turn of
    the scan) rolls the attention with them and the descriptor stays exactly yaw-invariant. The table starts
    at zero: a network that gains the bias computes exactly what it computed before; training adds layout.
    One table for all heads keeps the mask ``[W, W]`` (broadcast over batch and heads).
    """

    def __init__(self, width: int) -> None:
        super().__init__()
        self.table = nn.Parameter(torch.zeros(width))
        offsets = (torch.arange(width).unsqueeze(0) - torch.arange(width).unsqueeze(1)) % width
        self.register_buffer("offsets", offsets, persistent=False)

    def forward(self, tokens: int) -> torch.Tensor:
        """The ``[W, W]`` float mask for ``tokens`` (= W) column tokens."""
        if tokens != self.table.shape[0]:
            raise ValueError(f"the position bias was built for {self.table.shape[0]} columns, got {tokens}")
        return self.table[self.offsets]


def encode_with_bias(layer: nn.TransformerEncoderLayer, tokens: torch.Tensor,
                     bias: torch.Tensor) -> torch.Tensor:
    """``layer(tokens, src_mask=bias)`` for the post-norm layer of ``transformer_layer``, computed from its
    public parts: in eval mode the layer's own fused path returns NaN for an additive float mask with
    negative entries (torch 2.13, CPU), so it is not used here. Equal to the layer's training-mode output."""
    attended = layer.self_attn(tokens, tokens, tokens, attn_mask=bias, need_weights=False)[0]
    x = layer.norm1(tokens + layer.dropout1(attended))
    return layer.norm2(x + layer.dropout2(layer.linear2(layer.dropout(layer.activation(layer.linear1(x))))))


def transformer_layer(config: CCTNetConfig) -> nn.TransformerEncoderLayer:
    """One post-norm transformer encoder layer over column tokens (positions, if any, come as its mask)."""
    return nn.TransformerEncoderLayer(
        config.d_model, config.heads, config.ffn_dim, config.dropout, batch_first=True
    )


def check_input(x: torch.Tensor, height: int) -> None:
    """Raise ValueError unless ``x`` is a network input ``[B, 1, height, W]``."""
    if x.ndim != 4 or x.shape[1] != 1 or x.shape[2] != height:
        raise ValueError(f"expected input [B, 1, {height}, W], got {tuple(x.shape)}")
