"""Place-recognition metrics on rankings: Recall@N, Recall@1%, AR@N, precision-recall with F1max, yaw error.

Conventions:

* ``correct[q, k]`` says whether the k-th ranked database entry of query q is a true match. Rows must be
  given for *every* query that counts (has at least one true match in its database); a query whose true
  matches all fall outside the ranked list simply has no True in its row.
* Recall@N is the share of those queries with a true match among the top N (AR@N in the paper's Table 4
  is the same quantity). Two Recall@1% are kept:
  - ``recall_at_percent``: N = max(1, round(1% of that query's own database size)), so early queries
    (small databases) get fewer slots. This is the eval's ``recall_at_1pct``.
  - ``recall_at_sequence_percent``: one N for every query, max(1, round(1% of the sequence's frame
    count)). This is how OverlapTransformer's KITTI 00 script counts its top 1% (one N for every query: it
    scores up to the top 45 for the 4,541 frames of sequence 00), the protocol the paper's Recall@1% values
    (Table 2) appear to follow.
* The precision-recall curve thresholds the top-1 similarity of every evaluated query (loop-closure
  detection): a detection above the threshold is a true positive when the top-1 is correct, else a false
  positive; recall divides by the number of queries that have a true match at all.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

TOP_PERCENT: float = 1.0


def _as_bool_matrix(correct: np.ndarray) -> np.ndarray:
    correct = np.asarray(correct, dtype=bool)
    if correct.ndim != 2:
        raise ValueError(f"correct must be [queries, ranks], got shape {correct.shape}")
    return correct


def recall_at_n(correct: np.ndarray, n: int) -> float:
    """Share of queries with a true match among their top ``n`` ranked entries."""
    correct = _as_bool_matrix(correct)
    if n < 1:
        raise ValueError(f"n must be >= 1, got {n}")
    if correct.shape[0] == 0:
        return float("nan")
    if n > correct.shape[1]:
        raise ValueError(f"ranking holds only {correct.shape[1]} entries, cannot score Recall@{n}")
    return float(correct[:, :n].any(axis=1).mean())


def recall_curve(correct: np.ndarray, max_n: int) -> np.ndarray:
    """Recall@1..max_n as an array (AR@N)."""
    return np.array([recall_at_n(correct, n) for n in range(1, max_n + 1)])


def top_percent_count(database_size: int | np.ndarray, percent: float = TOP_PERCENT) -> np.ndarray:
    """How many entries "the top ``percent`` %" of a database of this size holds (at least 1)."""
    size = np.asarray(database_size)
    return np.maximum(1, np.round(size * percent / 100.0)).astype(np.int64)


def recall_at_percent(correct: np.ndarray, database_sizes: np.ndarray, percent: float = TOP_PERCENT) -> float:
    """Recall@percent%: per query, N is ``top_percent_count`` of its own database size."""
    correct = _as_bool_matrix(correct)
    sizes = np.asarray(database_sizes)
    if sizes.shape != (correct.shape[0],):
        raise ValueError(f"need one database size per query, got {sizes.shape} for {correct.shape[0]}")
    if correct.shape[0] == 0:
        return float("nan")
    counts = top_percent_count(sizes, percent)
    if counts.max() > correct.shape[1]:
        raise ValueError(f"ranking holds {correct.shape[1]} entries, Recall@{percent}% needs {counts.max()}")
    ranks = np.arange(correct.shape[1])[None, :]
    return float((correct & (ranks < counts[:, None])).any(axis=1).mean())


def recall_at_sequence_percent(correct: np.ndarray, sequence_length: int,
                               percent: float = TOP_PERCENT) -> float:
    """Recall@percent% as OverlapTransformer's KITTI 00 evaluation counts it: one N for every query,
    ``top_percent_count`` of the whole sequence's frame count (not of the query's own database)."""
    if sequence_length < 1:
        raise ValueError(f"sequence_length must be >= 1, got {sequence_length}")
    return recall_at_n(correct, int(top_percent_count(sequence_length, percent)))


@dataclass(frozen=True)
class PRCurve:
    """Precision and recall at each threshold (thresholds descending), plus the best F1."""

    precision: np.ndarray
    recall: np.ndarray
    thresholds: np.ndarray
    f1_max: float
    f1_threshold: float


def precision_recall(top1_score: np.ndarray, top1_correct: np.ndarray, has_match: np.ndarray) -> PRCurve:
    """PR curve of loop-closure detection from each query's top-1 similarity.

    Args:
        top1_score: (Q,) similarity of each evaluated query's best database entry (higher = more similar).
        top1_correct: (Q,) whether that entry is a true match.
        has_match: (Q,) whether the query has any true match in its database.
    """
    score = np.asarray(top1_score, dtype=np.float64)
    ok = np.asarray(top1_correct, dtype=bool)
    has = np.asarray(has_match, dtype=bool)
    if not score.shape == ok.shape == has.shape or score.ndim != 1:
        raise ValueError("top1_score, top1_correct and has_match must be 1-D arrays of one length")
    if np.any(ok & ~has):
        raise ValueError("a top-1 cannot be correct for a query without any true match")
    positives = int(has.sum())
    if len(score) == 0 or positives == 0:
        empty = np.zeros(0)
        return PRCurve(empty, empty, empty, 0.0, float("nan"))
    order = np.argsort(-score, kind="stable")
    s, c = score[order], ok[order]
    # Keep the last index of each distinct score, so tied scores enter together.
    last = np.r_[np.nonzero(np.diff(s))[0], len(s) - 1]
    tp = np.cumsum(c)[last]
    detections = last + 1
    precision = tp / detections
    recall = tp / positives
    with np.errstate(invalid="ignore", divide="ignore"):
        f1 = np.where(precision + recall > 0, 2 * precision * recall / (precision + recall), 0.0)
    best = int(np.argmax(f1))
    return PRCurve(precision, recall, s[last], float(f1[best]), float(s[last][best]))


def wrap_degrees(angle: np.ndarray) -> np.ndarray:
    """Map angles in degrees to (-180, 180]."""
    wrapped = np.mod(np.asarray(angle, dtype=np.float64) + 180.0, 360.0) - 180.0
    return np.where(wrapped == -180.0, 180.0, wrapped)


def yaw_errors(estimated_deg: np.ndarray, true_deg: np.ndarray) -> np.ndarray:
    """Absolute angular difference in degrees, in [0, 180]."""
    return np.abs(wrap_degrees(np.asarray(estimated_deg) - np.asarray(true_deg)))


def relative_yaw_deg(pose_q: np.ndarray, pose_r: np.ndarray) -> np.ndarray:
    """Yaw of the rotation that maps the reference cloud onto the query cloud, degrees (-180, 180].

    This is the angle ``model.yaw.estimate_yaw`` returns: if the query cloud is the reference cloud rotated
    by +theta about z, the relative transform ``pose_q^-1 @ pose_r`` rotates by theta. Accepts stacks.
    """
    pose_q = np.asarray(pose_q, dtype=np.float64)
    pose_r = np.asarray(pose_r, dtype=np.float64)
    rel = np.linalg.solve(pose_q, pose_r)
    return wrap_degrees(np.degrees(np.arctan2(rel[..., 1, 0], rel[..., 0, 0])))
