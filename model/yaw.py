"""Relative yaw between two scans from their yaw-equivariant column features (beyond the paper).

A rotation of the scan by ``+theta`` about z rolls the range image, and hence the column features of
CCTNet, by ``-theta / (360 / W)`` columns (model/range_image.py). The shift is recovered as the peak of the
circular cross-correlation of the two feature maps, computed with the FFT in O(C W log W), refined to a
fraction of a column by fitting a parabola through the peak and its two neighbours.
"""

from __future__ import annotations

import numpy as np

FULL_TURN_DEG: float = 360.0
HALF_TURN_DEG: float = 180.0
_TINY: float = 1e-12
MAX_SUBCOLUMN_OFFSET: float = 0.5  # a parabola vertex beyond half a column means the fit is not trustworthy


def _wrap_deg(angle: np.ndarray) -> np.ndarray:
    """Wrap degrees to (-180, 180]."""
    wrapped = np.mod(angle + HALF_TURN_DEG, FULL_TURN_DEG) - HALF_TURN_DEG
    return np.where(wrapped == -HALF_TURN_DEG, HALF_TURN_DEG, wrapped)


def circular_correlation(feat_query: np.ndarray, feat_ref: np.ndarray) -> np.ndarray:
    """Normalised circular cross-correlation over column shifts.

    Args:
        feat_query: ``[C, W]``.
        feat_ref: ``[C, W]`` or a batch ``[N, C, W]``.
    Returns:
        ``[W]`` (or ``[N, W]``): ``c[s] = sum_u <q[:, u], r[:, u + s]> / (|q| |r|)`` after removing each
        channel's mean over W; values in [-1, 1], 0 where a map is constant.
    """
    q = np.asarray(feat_query, dtype=np.float64)
    r = np.asarray(feat_ref, dtype=np.float64)
    if q.ndim != 2 or r.ndim not in (2, 3) or r.shape[-2:] != q.shape:
        raise ValueError(f"expected query [C, W] and reference [C, W] or [N, C, W], got {q.shape}, {r.shape}")
    return correlate(Spectra.of(q, query=True), Spectra.of(r))


class Spectra:
    """Feature maps ``[..., C, W]`` prepared for ``correlate``: each channel's mean over W removed, their
    real FFTs along W and their norms. Preparing the references once serves any number of queries (the
    lateral views of ``model.rerank.align_lateral``) with results identical to ``circular_correlation``'s."""

    def __init__(self, spectrum: np.ndarray, norm: np.ndarray, width: int) -> None:
        self.spectrum, self.norm, self.width = spectrum, norm, width

    @classmethod
    def of(cls, features: np.ndarray, query: bool = False) -> Spectra:
        """``query``: one map ``[C, W]`` whose norm is taken as ``np.linalg.norm`` of the whole map (the
        references' per map over its two axes: the two sum in different orders)."""
        x = np.asarray(features, dtype=np.float64)
        x = x - x.mean(axis=-1, keepdims=True)
        norm = np.linalg.norm(x) if query else np.linalg.norm(x, axis=(-2, -1))
        return cls(np.fft.rfft(x, axis=-1), norm, x.shape[-1])


def correlate(query: Spectra, refs: Spectra) -> np.ndarray:
    """``circular_correlation`` of a prepared query ``[C, W]`` with prepared references."""
    spectrum = np.conj(query.spectrum) * refs.spectrum
    corr = np.fft.irfft(spectrum.sum(axis=-2), n=query.width, axis=-1)
    norm = query.norm * refs.norm
    return corr / np.maximum(norm, _TINY)[..., None]


def estimate_yaw_batch(feat_query: np.ndarray, feat_refs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``estimate_yaw`` against N references ``[N, C, W]``; returns (yaw_deg ``[N]``, score ``[N]``)."""
    return yaw_of_correlation(np.atleast_2d(circular_correlation(feat_query, feat_refs)))


def yaw_of_correlation(corr: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(yaw_deg ``[N]``, score ``[N]``) of correlations ``[N, W]``: the peak, refined by the parabola
    through it and its two neighbours."""
    width = corr.shape[-1]
    rows = np.arange(corr.shape[0])
    peak = corr.argmax(axis=-1)
    left = corr[rows, (peak - 1) % width]
    centre = corr[rows, peak]
    right = corr[rows, (peak + 1) % width]
    curvature = left - 2.0 * centre + right
    safe = np.abs(curvature) > _TINY
    offset = np.where(safe, 0.5 * (left - right) / np.where(safe, curvature, 1.0), 0.0)
    offset = np.clip(offset, -MAX_SUBCOLUMN_OFFSET, MAX_SUBCOLUMN_OFFSET)
    yaw = _wrap_deg((peak + offset) * (FULL_TURN_DEG / width))
    return yaw, centre


def estimate_yaw(feat_query: np.ndarray, feat_ref: np.ndarray) -> tuple[float, float]:
    """Relative yaw from column features ``[C, W]`` of a query and a reference scan.

    If the query cloud is the reference cloud rotated by ``+theta`` about z, returns ``theta`` in degrees,
    wrapped to (-180, 180], with sub-column resolution; ``score`` is the normalised correlation at the peak
    (1 = identical up to the shift).
    """
    feat_ref = np.asarray(feat_ref)
    if feat_ref.ndim != 2:
        raise ValueError(f"expected reference [C, W], got {feat_ref.shape}")
    yaw, score = estimate_yaw_batch(feat_query, feat_ref[None])
    return float(yaw[0]), float(score[0])
