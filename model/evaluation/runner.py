"""Running the protocol: every method's scorer, each query against its database, the results written.

The network's rows are CCTNet's descriptor and one row per recogniser profile (``RecognizerScorer``:
``model.recognition.PROFILES`` with ``--set`` overrides), then the baselines.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import numpy as np

from model import metrics
from model.evaluation.baselines import BASELINES, check_baselines
from model.evaluation.ground_truth import GroundTruth, first_correct, ground_truth
from model.evaluation.protocol import (
    EvalConfig,
    Ranker,
    Scorer,
    database_of,
    faces_away,
    nearest_frame,
    path_lengths,
    query_shifts,
)
from model.evaluation.report import MethodResult, movable_breakdown, write_results
from model.scan_cache import CachedSequence


def evaluate_scorer(scorer: Scorer | Ranker, seq: CachedSequence, gt: GroundTruth, config: EvalConfig,
                    with_yaw: bool = True, progress: bool = True) -> MethodResult:
    """Run the protocol for one method on one sequence (a tqdm bar over queries when `progress`)."""
    from tqdm import tqdm

    n = len(seq)
    rows_correct: list[np.ndarray] = []
    db_sizes: list[int] = []
    top1_score, top1_ok, has_match, top1_rows = [], [], [], []
    search_seconds = 0.0
    sequence_count = int(metrics.top_percent_count(n))
    path = path_lengths(seq.poses)
    for i in tqdm(range(n), desc=f"query {scorer.name}", unit="query", disable=not progress):
        db = database_of(i, config, path)
        if len(db) == 0:
            continue
        start = time.perf_counter()
        depth = int(min(len(db), max(config.top_n, sequence_count, metrics.top_percent_count(len(db)))))
        if hasattr(scorer, "rank"):
            top, best = scorer.rank(i, db, depth)
        else:
            scores = np.asarray(scorer.scores(i, db), dtype=np.float64)
            top = np.argpartition(-scores, depth - 1)[:depth] if depth < len(db) else np.arange(len(db))
            top = top[np.argsort(-scores[top], kind="stable")]
            best = float(scores[top[0]])
        search_seconds += time.perf_counter() - start
        ranked = db[top]
        matched = gt.has_match(i, db)
        hit = first_correct(gt, i, ranked) if matched else -1
        correct = np.zeros(len(ranked), dtype=bool)
        if hit >= 0:
            correct[hit] = True
        top1_score.append(best)
        top1_ok.append(bool(correct[0]))
        has_match.append(matched)
        row = {"query": i, "match": int(ranked[0]), "correct": bool(correct[0]), "has_match": matched,
               "score": float(best)}
        if matched:
            nearest, row["nearest_m"] = nearest_frame(seq.poses, i, db)
            row["reverse"] = faces_away(seq.poses, i, nearest)
        top1_rows.append(row)
        if matched:
            padded = np.zeros(max(config.top_n, depth), dtype=bool)
            padded[: len(correct)] = correct
            rows_correct.append(padded)
            db_sizes.append(len(db))
    search_ms = search_seconds / max(1, len(top1_rows)) * 1000
    gt.save()
    width = max([config.top_n, sequence_count, *(len(r) for r in rows_correct)])
    correct_mat = np.zeros((len(rows_correct), width), dtype=bool)
    for k, row in enumerate(rows_correct):
        correct_mat[k, : len(row)] = row
    pr = metrics.precision_recall(np.array(top1_score), np.array(top1_ok), np.array(has_match))
    result = MethodResult(
        name=scorer.name,
        recall_at_1=metrics.recall_at_n(correct_mat, 1) if len(correct_mat) else float("nan"),
        recall_at_1pct=metrics.recall_at_percent(correct_mat, np.array(db_sizes)) if len(correct_mat)
        else float("nan"),
        recall_at_1pct_sequence=metrics.recall_at_sequence_percent(correct_mat, n) if len(correct_mat)
        else float("nan"),
        ar=metrics.recall_curve(correct_mat, config.top_n).tolist() if len(correct_mat) else [],
        f1_max=pr.f1_max,
        queries_with_match=len(rows_correct),
        queries_evaluated=len(top1_rows),
        encode_ms_per_scan=getattr(scorer, "encode_ms", None),
        search_ms_per_query=search_ms,
        pr_precision=pr.precision.tolist(),
        pr_recall=pr.recall.tolist(),
        top1=top1_rows,
    )
    yaw_fn = getattr(scorer, "yaw_many", None)
    good = np.array([(r["query"], r["match"]) for r in top1_rows if r["correct"]], dtype=np.int64)
    if with_yaw and yaw_fn is not None and len(good):
        try:
            estimated = yaw_fn(good)
        except ImportError:
            estimated = None
        if estimated is not None:
            shifts = query_shifts(seq, config)
            true = metrics.relative_yaw_deg(seq.poses[good[:, 0]], seq.poses[good[:, 1]])
            if shifts is not None:
                # Rolling the query image by +s columns turns its cloud by -s columns' worth of yaw.
                true = metrics.wrap_degrees(true - shifts[good[:, 0]] * seq.spec.column_deg)
            err = metrics.yaw_errors(estimated, true)
            err = err[np.isfinite(err)]  # a method may give no yaw for some pairs (MapClosures: NaN)
            if len(err):
                result.yaw_error_mean_deg = float(err.mean())
                result.yaw_error_median_deg = float(np.median(err))
    return result


def profile_label(name: str, overrides: dict[str, Any] | None) -> str:
    """The row name of a profile: ``default`` or ``default candidates=50``."""
    extra = " ".join(f"{k}={v}" for k, v in (overrides or {}).items())
    return f"{name} {extra}".strip()


def build_scorers(seq: CachedSequence, config: EvalConfig, checkpoints: list[tuple[str, Path]],
                  baselines: list[str], device: str = "cpu", progress: bool = True,
                  backend: str = "torch", profiles: tuple[str, ...] = (),
                  overrides: dict[str, Any] | None = None) -> list[Any]:
    """Scorers for the named checkpoints (label, path) and baselines (``BASELINES``): per checkpoint its
    descriptor's row, then one ``RecognizerScorer`` row per profile in ``profiles`` (each with
    ``overrides``, field -> value of ``model.recognition.RecognizerConfig``).

    "m2dp" and "map_closures" need optional packages (``pip install -e '.[baselines]'``); without them
    this raises ImportError naming the pip command before any other scorer is built. ``backend="onnx"``
    encodes through ONNX Runtime (model/onnx_encoder.py), the service's default encoder.
    """
    from model.checkpoint import load_model
    from model.evaluation.baselines import (
        FastHistogramScorer,
        M2DPScorer,
        MapClosuresScorer,
        ScanContextScorer,
    )
    from model.evaluation.scorers import NetworkScorer, RecognizerScorer
    from model.recognition import profile_config

    check_baselines(baselines)
    configs = [(name, profile_config(name, overrides)) for name in profiles]  # ValueError before any work
    scorers: list[Any] = []
    for label, path in checkpoints:
        model = load_model(path, device=device)
        if model.spec.shape != seq.spec.shape:
            raise ValueError(f"{path}: model geometry {model.spec.shape} != data {seq.spec.shape}")
        if backend == "onnx":
            import torch

            from model.onnx_encoder import OnnxEncoder

            model = OnnxEncoder(model, threads=torch.get_num_threads())
        elif backend != "torch":
            raise ValueError(f"unknown backend {backend!r}; known: torch, onnx")
        base = NetworkScorer(model, seq, config, name=label, progress=progress)
        scorers.append(base)
        scorers.extend(RecognizerScorer(base, profile, f"{label} {profile_label(name, overrides)}")
                       for name, profile in configs)
    for name in baselines:
        if name == "scan_context":
            scorers.append(ScanContextScorer(seq, config, progress=progress))
        elif name == "fast_histogram":
            scorers.append(FastHistogramScorer(seq, config))
        elif name == "m2dp":
            scorers.append(M2DPScorer(seq, config, progress=progress))
        elif name.partition(":")[0] == "map_closures":
            window = name.partition(":")[2]
            scorers.append(MapClosuresScorer(seq, config, window=int(window) if window else None,
                                             progress=progress))
        else:
            raise ValueError(f"unknown baseline {name!r}; known: {', '.join(BASELINES)}")
    return scorers


def run_evaluation(seq: CachedSequence, config: EvalConfig, checkpoints: list[tuple[str, Path]],
                   baselines: list[str], out_dir: Path, cache_dir: Path | None, device: str = "cpu",
                   progress: bool = True, title: str | None = None, backend: str = "torch",
                   profiles: tuple[str, ...] = (), overrides: dict[str, Any] | None = None,
                   closure_radius_m: float | None = None) -> tuple[list[MethodResult], dict]:
    """Ground truth, every method, the table and the plots for one sequence; the resolved recogniser
    configs are written into results.json next to the rows they scored. With ``closure_radius_m`` also the
    loop-closure metrics of every method (model/evaluation/closures.py), appended to results.txt and in
    results.json's ``closures``."""
    from model.recognition import profile_config

    gt = ground_truth(seq, config, cache_dir, device=device, progress=progress)
    scorers = build_scorers(seq, config, checkpoints, baselines, device=device, progress=progress,
                            backend=backend, profiles=profiles, overrides=overrides)
    results = [evaluate_scorer(s, seq, gt, config, progress=progress) for s in scorers]
    extra = {"sequence": seq.name, "frames": len(seq), "ground_truth_seconds": gt.seconds,
             "ground_truth_pairs": gt.pairs_computed,
             "ground_truth_pairs_cached": len(getattr(gt, "memo", {})),
             "seconds_per_1000_pairs": gt.seconds / gt.pairs_computed * 1000 if gt.pairs_computed else None,
             "recognizer_profiles": {profile_label(name, overrides):
                                     profile_config(name, overrides).model_dump() for name in profiles},
             "movables": movable_breakdown(results, seq)}
    if closure_radius_m is not None:
        from model.evaluation.closures import closure_results, format_closures

        closures = closure_results(scorers, results, seq, config, closure_radius_m)
        extra["closures"] = [c.summary() for c in closures]
    paths = write_results(results, out_dir, config, extra, seq, title or seq.name)
    if closure_radius_m is not None:
        with paths["table_txt"].open("a") as fh:
            fh.write("\n" + format_closures(closures) + "\n")
    return results, {k: str(v) for k, v in paths.items()} | extra
