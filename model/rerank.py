"""Second retrieval stage (beyond the paper): re-rank the descriptor's best candidates by range alignment.

CCTNet's descriptor finds the right neighbourhood but ranks poorly within it (docs/evaluation.md: Recall@1
0.13 on val with the 4 m criterion, against 0.53 with the overlap criterion). A range image rotates with the
scan as a pure column shift, so two scans from nearly the same place align, after the right shift, much
better than two scans 20 m apart. The stage:

1. take the ``candidates`` most similar keyframes by descriptor;
2. circularly cross-correlate the query's range image with each candidate's, over all column shifts
   (``model.yaw.estimate_yaw_batch`` on the images themselves, rows as channels, FFT, O(H W log W) each);
3. order the candidates by the correlation peak; the peak's shift is the relative yaw.

On the validation split (the only split used to choose the service's default of 50 candidates,
``CCTNET_RERANK_CANDIDATES``), with the shipped model:
Recall@1 0.527 -> 0.596 / 0.650 / 0.644 for 25 / 50 / 100 candidates (overlap criterion), and 0.130 -> 0.561
with 50 candidates (4 m criterion); aligning against every database frame instead of the descriptor's top 50
gave 0.596, so the two stages do better together than either alone. Measured with the
``cctnet eval --rerank`` option; commands and test-split figures are in docs/evaluation.md.
"""

from __future__ import annotations

import numpy as np

from model.yaw import estimate_yaw_batch

# Ranges are correlated as metres; empty pixels (model.range_image.INVALID_RANGE, -1) count as 0 m.
EMPTY_AS: float = 0.0


def alignment_input(range_images: np.ndarray) -> np.ndarray:
    """Range images ``[..., H, W]`` as correlated: float32 metres with empty pixels set to ``EMPTY_AS``."""
    images = np.asarray(range_images, dtype=np.float32)
    return np.where(images > 0, images, np.float32(EMPTY_AS)).astype(np.float32)


def align(query_range: np.ndarray, candidate_ranges: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Relative yaw (degrees, the convention of ``model.yaw.estimate_yaw``) and alignment score of the query
    range image ``[H, W]`` against each candidate ``[N, H, W]``; the score is the normalised circular
    cross-correlation at its peak, in [-1, 1]."""
    query = alignment_input(query_range)
    candidates = alignment_input(candidate_ranges)
    if query.ndim != 2 or candidates.ndim != 3 or candidates.shape[1:] != query.shape:
        raise ValueError(f"expected query [H, W] and candidates [N, H, W], got {query.shape}, "
                         f"{candidates.shape}")
    if len(candidates) == 0:
        return np.zeros(0), np.zeros(0)
    return estimate_yaw_batch(query, candidates)


def rerank_order(scores: np.ndarray) -> np.ndarray:
    """Indices that sort alignment scores best first (stable: ties keep the descriptor's order)."""
    return np.argsort(-np.asarray(scores, dtype=np.float64), kind="stable")
