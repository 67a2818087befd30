"""Loop closures as a SLAM back-end sees them: one proposed closure per query, accepted or not.

Each query with a non-empty database (``model.evaluation.protocol.database_of``) proposes one closure: for
a method that verifies (the recogniser with ``verify_top > 0``) the verified hit with the highest verified
overlap, scored by that overlap; for any other method its top-1, scored by its similarity (it has no
relative pose). The closure is *true* when its keyframe lies within ``radius_m`` of the query (ground-truth
positions); the query *has a revisit* when any frame of its database does. Over the threshold on the score:

* precision = true accepted / accepted, recall = true accepted / queries with a revisit (the PR curve of
  ``model.metrics.precision_recall``); recall at 100 % precision is the highest recall of a threshold that
  accepts no false closure, F1max the best F1;
* at the method's own threshold (``accept_min_overlap`` for the recogniser): the accepted, the false ones,
  the false loops among the queries without a revisit, and the relative translation and rotation error of
  the true accepted closures against the ground-truth relative pose (keyframe^-1 @ query).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

from model import metrics
from model.evaluation.protocol import EvalConfig, database_of, path_lengths, query_shifts
from model.scan_cache import CachedSequence

CLOSURE_RADIUS_M: float = 8.0  # issue 41's criterion: a genuine revisit within 8 m


@dataclass(frozen=True)
class ClosureCase:
    """One query's proposed closure: ``keyframe`` (-1: none), its ``score`` (-inf: none), the estimated
    keyframe_T_query ``pose`` (None: the method gives none), whether it is ``true`` and whether the query
    ``has_revisit``."""

    query: int
    keyframe: int
    score: float
    pose: np.ndarray | None
    true: bool
    has_revisit: bool


@dataclass
class ClosureResult:
    name: str
    threshold: float | None
    radius_m: float
    queries: int
    revisit_queries: int
    recall_at_100p: float
    threshold_at_100p: float | None
    f1_max: float
    accepted: int = 0
    false_accepted: int = 0
    false_loops_without_revisit: int = 0
    recall_at_threshold: float = float("nan")
    translation_error_median_m: float | None = None
    rotation_error_median_deg: float | None = None
    translation_error_p90_m: float | None = None
    rotation_error_p90_deg: float | None = None
    errors: list[tuple[int, int, float, float]] = field(default_factory=list)  # query, keyframe, m, deg

    def summary(self) -> dict[str, Any]:
        return {k: v for k, v in asdict(self).items() if k != "errors"}


def true_relative_pose(seq: CachedSequence, config: EvalConfig, query: int, keyframe: int) -> np.ndarray:
    """Ground-truth keyframe_T_query of the query's image as evaluated (a rolled query image turns its
    cloud by minus its shift's yaw: ``model.evaluation.runner``)."""
    pose = np.linalg.solve(seq.poses[keyframe], seq.poses[query])
    shifts = query_shifts(seq, config)
    if shifts is not None:
        a = np.radians(shifts[query] * seq.spec.column_deg)
        turn = np.eye(4)
        turn[0, 0], turn[0, 1], turn[1, 0], turn[1, 1] = np.cos(a), -np.sin(a), np.sin(a), np.cos(a)
        pose = pose @ turn
    return pose


def pose_errors(estimated: np.ndarray, true: np.ndarray) -> tuple[float, float]:
    """Translation (m) and rotation (deg) of ``true^-1 @ estimated``."""
    err = np.linalg.solve(true, estimated)
    cos = np.clip((np.trace(err[:3, :3]) - 1.0) / 2.0, -1.0, 1.0)
    return float(np.linalg.norm(err[:3, 3])), float(np.degrees(np.arccos(cos)))


def _revisits(seq: CachedSequence, config: EvalConfig, queries: list[int],
              radius_m: float) -> dict[int, bool]:
    path = path_lengths(seq.poses)
    xyz = seq.poses[:, :3, 3]
    out = {}
    for q in queries:
        db = database_of(q, config, path)
        out[q] = bool(len(db)) and bool((np.linalg.norm(xyz[db] - xyz[q], axis=1) <= radius_m).any())
    return out


def cases_from_proposals(seq: CachedSequence, config: EvalConfig,
                         proposals: dict[int, tuple[int, float, np.ndarray | None]],
                         radius_m: float = CLOSURE_RADIUS_M) -> list[ClosureCase]:
    """``proposals``: query -> (keyframe or -1, score, pose or None), one per evaluated query."""
    xyz = seq.poses[:, :3, 3]
    revisit = _revisits(seq, config, sorted(proposals), radius_m)
    cases = []
    for q in sorted(proposals):
        kf, score, pose = proposals[q]
        true = kf >= 0 and bool(np.linalg.norm(xyz[kf] - xyz[q]) <= radius_m)
        cases.append(ClosureCase(q, kf, float(score), pose, true, revisit[q]))
    return cases


def verified_proposals(verified: dict[int, list[Any]]) -> dict[int, tuple[int, float, np.ndarray | None]]:
    """query -> its verified hits (``Match`` with ``verification``): the one of highest accept score
    (``Verification.accept_score``: the verified overlap of a converged registration with enough raised
    points), or none."""
    out: dict[int, tuple[int, float, np.ndarray | None]] = {}
    for q, matches in verified.items():
        best = (-1, float("-inf"), None)
        for m in matches:
            v = m.verification
            if v is not None and v.accept_score > 0 and v.accept_score > best[1]:
                best = (m.keyframe_id, v.accept_score, v.pose)
        out[q] = best
    return out


def closure_result(name: str, seq: CachedSequence, config: EvalConfig, cases: list[ClosureCase],
                   threshold: float | None, radius_m: float = CLOSURE_RADIUS_M) -> ClosureResult:
    """The metrics of the module docstring over ``cases``; ``threshold`` None: the PR curve alone."""
    score = np.array([c.score for c in cases], dtype=np.float64)
    true = np.array([c.true for c in cases], dtype=bool)
    has = np.array([c.has_revisit for c in cases], dtype=bool)
    proposed = np.isfinite(score)
    pr = metrics.precision_recall(np.where(proposed, score, -1e30), true, has)
    perfect = (pr.precision >= 1.0) if len(pr.precision) else np.zeros(0, dtype=bool)
    recall100 = float(pr.recall[perfect].max()) if perfect.any() else 0.0
    at100 = float(pr.thresholds[perfect][np.argmax(pr.recall[perfect])]) if perfect.any() else None
    result = ClosureResult(name, threshold, radius_m, len(cases), int(has.sum()), recall100, at100,
                           float(pr.f1_max) if np.isfinite(pr.f1_max) else float("nan"))
    if threshold is None:
        return result
    accepted = proposed & (score >= threshold)
    result.accepted = int(accepted.sum())
    result.false_accepted = int((accepted & ~true).sum())
    result.false_loops_without_revisit = int((accepted & ~has).sum())
    result.recall_at_threshold = float((accepted & true).sum() / has.sum()) if has.any() else float("nan")
    for c, ok in zip(cases, accepted & true, strict=True):
        if ok and c.pose is not None:
            t, r = pose_errors(c.pose, true_relative_pose(seq, config, c.query, c.keyframe))
            result.errors.append((c.query, c.keyframe, t, r))
    if result.errors:
        t = np.array([e[2] for e in result.errors])
        r = np.array([e[3] for e in result.errors])
        result.translation_error_median_m, result.rotation_error_median_deg = float(np.median(t)), float(
            np.median(r))
        result.translation_error_p90_m = float(np.percentile(t, 90))
        result.rotation_error_p90_deg = float(np.percentile(r, 90))
    return result


def closure_results(scorers: list[Any], results: list[Any], seq: CachedSequence, config: EvalConfig,
                    radius_m: float = CLOSURE_RADIUS_M) -> list[ClosureResult]:
    """One ``ClosureResult`` per evaluated method (``results[i]`` of ``scorers[i]``, after
    ``model.evaluation.runner.evaluate_scorer``): a verifying recogniser by its verified hits at its
    ``accept_min_overlap``, any other method by its top-1 similarity (PR curve only: no threshold)."""
    out = []
    for scorer, result in zip(scorers, results, strict=True):
        rows = {r["query"]: r for r in result.top1}
        config_of = getattr(scorer, "config", None)
        if config_of is not None and getattr(config_of, "verify_top", 0) > 0:
            proposals = verified_proposals({q: scorer.verified.get(q, []) for q in rows})
            threshold: float | None = config_of.accept_min_overlap
        else:
            proposals = {q: (r["match"], r["score"], None) for q, r in rows.items()}
            threshold = None
        cases = cases_from_proposals(seq, config, proposals, radius_m)
        out.append(closure_result(scorer.name, seq, config, cases, threshold, radius_m))
    return out


def threshold_sweep(cases: list[ClosureCase], thresholds: np.ndarray) -> list[dict[str, float]]:
    """Per threshold: accepted, false accepted, precision and recall (as ``closure_result``)."""
    score = np.array([c.score for c in cases], dtype=np.float64)
    true = np.array([c.true for c in cases], dtype=bool)
    revisits = max(1, sum(c.has_revisit for c in cases))
    rows = []
    for t in thresholds:
        accepted = np.isfinite(score) & (score >= t)
        n, tp = int(accepted.sum()), int((accepted & true).sum())
        rows.append({"threshold": float(t), "accepted": n, "false": n - tp,
                     "precision": tp / n if n else 1.0, "recall": tp / revisits})
    return rows


def format_closures(results: list[ClosureResult]) -> str:
    """A plain-text table of the closure metrics."""
    head = (f"{'method':32s} {'R@100P':>6s} {'F1max':>6s} {'thresh':>6s} {'accept':>6s} {'false':>5s} "
            f"{'noRev':>5s} {'t med':>6s} {'r med':>6s} {'revisit':>7s}")
    lines = [f"loop closures (true within {results[0].radius_m:g} m)" if results else "", head,
             "-" * len(head)]
    for r in results:
        thr = f"{r.threshold:6.3f}" if r.threshold is not None else f"{'-':>6s}"
        t_med, r_med = r.translation_error_median_m, r.rotation_error_median_deg
        t = f"{t_med:5.3f}m" if t_med is not None else f"{'-':>6s}"
        a = f"{r_med:5.2f}d" if r_med is not None else f"{'-':>6s}"
        acc = f"{r.accepted:6d} {r.false_accepted:5d} {r.false_loops_without_revisit:5d}" \
            if r.threshold is not None else f"{'-':>6s} {'-':>5s} {'-':>5s}"
        lines.append(f"{r.name:32s} {r.recall_at_100p:6.3f} {r.f1_max:6.3f} {thr} {acc} {t} {a} "
                     f"{r.revisit_queries:7d}")
    return "\n".join(lines)
