"""Azimuth spectrum: a yaw-invariant term that keeps where around the sensor the features lie.

NetVLAD sums over the column tokens, so the descriptor of a scan is a bag of columns: it cannot tell a
facade on one side of the sensor from the same facade split into two halves on opposite sides. The
magnitude of the circular discrete Fourier transform of each feature channel over the W columns keeps part
of that layout (bin k: how strongly the channel varies k times around the sensor; the facade on one side
weighs on bin 1, the split one on bin 2) and is exactly invariant to a circular column shift, i.e. to yaw:
shifting the columns by s multiplies bin k by exp(-2 pi i k s / W), which leaves its magnitude unchanged.
(It is also blind to a mirror image of the scan, and to how the channels' phases line up.)

``descriptor_with_spectrum`` appends bins 1..K of every channel, L2-normalised, to the NetVLAD descriptor,
weighted so that the cosine of two outputs is ``(cos_netvlad + weight * cos_spectrum) / (1 + weight)``.
Bin 0 (the channel mean) is left out: NetVLAD already describes the bag of columns.

The transform is two matrix products with a cosine and a sine basis built for the features' width, which
the ONNX export traces as constants (no FFT operator needed).
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F

NORM_EPS: float = 1e-12  # as model.netvlad: keeps an all-zero input finite
MAGNITUDE_EPS: float = 1e-12  # inside the square root: a finite gradient where a bin is exactly zero


def azimuth_spectrum(features: torch.Tensor, bins: int) -> torch.Tensor:
    """Column features ``[B, C, W]`` -> magnitudes of DFT bins 1..``bins`` over W, ``[B, C * bins]``."""
    width = features.shape[-1]
    if not 1 <= bins <= width // 2:
        raise ValueError(f"spectrum bins must be in [1, {width // 2}] for {width} columns, got {bins}")
    columns = torch.arange(width, dtype=torch.float32, device=features.device)
    frequencies = torch.arange(1, bins + 1, dtype=torch.float32, device=features.device)
    phase = (2.0 * math.pi / width) * columns[:, None] * frequencies[None, :]  # [W, bins]
    x = features.float()
    real = x @ torch.cos(phase)
    imag = x @ torch.sin(phase)
    magnitude = torch.sqrt(real * real + imag * imag + MAGNITUDE_EPS)  # [B, C, bins]
    return magnitude.flatten(1)


def descriptor_with_spectrum(descriptor: torch.Tensor, features: torch.Tensor, bins: int,
                             weight: float) -> torch.Tensor:
    """The unit-norm NetVLAD ``descriptor`` ``[B, D]`` with the weighted spectrum of ``features`` appended:
    ``[B, D + C * bins]``, unit norm."""
    spectrum = F.normalize(azimuth_spectrum(features, bins), dim=1, eps=NORM_EPS)
    joined = torch.cat([descriptor, math.sqrt(weight) * spectrum.to(descriptor.dtype)], dim=1)
    return joined / math.sqrt(1.0 + weight)
