"""Hyperparameters shared by CCTNet and the OverlapTransformer-style baseline, and the CCM layout they imply.

``CCTNetConfig`` is the one config both networks are built from (``arch`` picks which, see
``model.cctnet.build_model``); the CCM's kernel sizes are Table 1 of the paper and its vertical strides are
derived from the image height. Pure Python: importing this module needs no torch.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields
from typing import Any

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
        relative_position_bias: (CCTNet) the self-attention over column tokens adds a learned bias by the
            circular column offset between query and key token (``model.layers.CircularPositionBias``); the
            descriptor stays exactly yaw-invariant, inputs must have ``width`` columns. Off = no positions.
        azimuth_spectrum_bins: (CCTNet) append the magnitudes of DFT bins 1..K of the column features over
            azimuth to the descriptor (``model.spectrum``): layout around the sensor, exactly yaw-invariant,
            no weights. 0 = off (the paper's descriptor).
        azimuth_spectrum_weight: the spectrum's weight w in the descriptor cosine, (cos_netvlad + w *
            cos_spectrum) / (1 + w).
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
    relative_position_bias: bool = False
    azimuth_spectrum_bins: int = 0
    azimuth_spectrum_weight: float = 1.0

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
        if self.relative_position_bias and self.arch != ARCH_CCTNET:
            raise ValueError(f"relative_position_bias is a CCTNet option; arch {self.arch!r} has none")
        if not 0 <= self.azimuth_spectrum_bins <= self.width // 2:
            raise ValueError(f"azimuth_spectrum_bins must be in [0, {self.width // 2}], "
                             f"got {self.azimuth_spectrum_bins}")
        if self.azimuth_spectrum_bins and self.arch != ARCH_CCTNET:
            raise ValueError(f"azimuth_spectrum_bins is a CCTNet option; arch {self.arch!r} has none")
        if not self.azimuth_spectrum_weight > 0:
            raise ValueError(f"azimuth_spectrum_weight must be positive, got {self.azimuth_spectrum_weight}")

    @property
    def output_dim(self) -> int:
        """Length of the descriptor the model emits: the NetVLAD + MLP part and the azimuth spectrum."""
        return self.descriptor_dim + self.d_model * self.azimuth_spectrum_bins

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
