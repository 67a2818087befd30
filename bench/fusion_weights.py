"""Maintainer command: the second stage's descriptor and BEV weights for a checkpoint, swept on validation.

The fused score of a candidate is linear in the two weights (model/recognition/rescoring.py):
``score = rest + descriptor_weight x similarity + bev_weight x BEV score``, where ``rest`` (alignment, ring
key) does not depend on them. So each query is re-scored once, by the recogniser of the ``default`` profile
with verification off, and every weight pair of the grid re-orders the same candidates the way the service
does (``Recognizer.placed``: distinct places, then the nearest agreeing frame) and is scored by the
evaluation protocol (Recall@1 of ``cctnet eval``). Every ``--check-every``-th query is also answered by
``Recognizer.recognize`` itself, and the replay at the profile's own weights must give its exact order (the
script stops otherwise), so the sweep scores what the service would answer.

Usage::

    python -m bench.fusion_weights --checkpoint PATH --split DIR [--split DIR ...] \\
        [--criterion distance --exclusion 33] [--descriptor-weights 0,0.3,1] [--bev-weights 2] [--out F] \\
        [--records DIR]

Prints Recall@1 per split and weight pair and the mean over the splits; validation splits only.
"""

from __future__ import annotations

import argparse
import json
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from model.evaluation.scorers import RecognizerScorer
from model.recognition import Match, RecognizerConfig

DEFAULT_DESCRIPTOR_WEIGHTS = (0.0, 0.3, 1.0, 2.0, 3.0, 5.0)
DEFAULT_BEV_WEIGHTS = (1.0, 2.0, 8.0, 32.0, 100.0, 200.0, 1000.0)
DEFAULT_CHECK_EVERY = 10


class RecordingScorer(RecognizerScorer):
    """A ``RecognizerScorer`` that keeps each query's re-scored candidates (before placement) and answers at
    its own config's weights through the replay, checked against ``recognize`` every ``check_every``-th
    query."""

    def __init__(self, *args: Any, check_every: int = DEFAULT_CHECK_EVERY, progress: Any = None,
                 **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self.check_every = check_every
        self.progress = progress  # a tqdm bar advanced once per query, or None
        self.records: dict[int, tuple[list[Match], int]] = {}
        self.checked = 0

    def rank(self, query: int, database: np.ndarray, depth: int) -> tuple[np.ndarray, float]:
        from model.recognition.memory import MemoryIndex

        index = MemoryIndex(self.base.db, database, self.ring_keys)
        q = self.query(query)
        ranked, key = self.recognizer.candidates(q, depth, index, self.source)
        rescored = self.recognizer.rescorer(self.source, q.image, q.spec, [kid for kid, _ in ranked],
                                            dict(ranked), key, {})
        if rescored is None:
            raise RuntimeError(f"query {query}: a candidate has no range image of the query's shape")
        self.records[query] = (rescored.matches, depth)
        own = self.replayed(query, self.config.descriptor_weight, self.config.bev_weight)
        ids = [m.keyframe_id for m in own]
        if self.check_every and query % self.check_every == 0:
            served = self.recognizer.recognize(q, depth, index, self.source, yaw=False, verify=False)
            if [m.keyframe_id for m in served.matches] != ids:
                raise RuntimeError(f"query {query}: the replay does not reproduce the recogniser's order")
            self.checked += 1
        if self.progress is not None:
            self.progress.update()
        return self.positions(query, database, ids, depth), rescored.best_score

    def replayed(self, query: int, descriptor_weight: float, bev_weight: float) -> list[Match]:
        """The query's answer with the two weights replaced."""
        matches, depth = self.records[query]
        cfg = self.config
        similarity = np.array([m.similarity for m in matches])
        bev = np.array([m.bev_score or 0.0 for m in matches])
        fused = np.array([m.score for m in matches])
        rest = fused - cfg.descriptor_weight * similarity - cfg.bev_weight * bev
        score = rest + descriptor_weight * similarity + bev_weight * bev
        order = np.argsort(-score, kind="stable")
        reordered = [replace(matches[i], score=float(score[i])) for i in order]
        return self.recognizer.placed(self.source, reordered, cfg.min_separation_m, depth)


class ReplayedScorer:
    """One weight pair's answers from a ``RecordingScorer``'s candidates (a protocol ``Ranker``)."""

    def __init__(self, recording: RecordingScorer, descriptor_weight: float, bev_weight: float) -> None:
        self.recording = recording
        self.weights = (descriptor_weight, bev_weight)
        self.name = f"descriptor_weight={descriptor_weight:g} bev_weight={bev_weight:g}"

    def rank(self, query: int, database: np.ndarray, depth: int) -> tuple[np.ndarray, float]:
        hits = self.recording.replayed(query, *self.weights)
        ids = [m.keyframe_id for m in hits]
        return self.recording.positions(query, database, ids, depth), hits[0].score if hits else float("nan")


def sweep_sequence(seq: Any, config: Any, model: Any, model_digest: str, cache: Path,
                   grid: list[tuple[float, float]], check_every: int,
                   records: Path | None = None) -> dict[str, Any]:
    """Recall@1 (and its counts) of each weight pair on one sequence, for a loaded ``model`` whose checkpoint
    file has the SHA-256 ``model_digest``. With ``records`` (a file), the re-scored candidates are read from
    it when it was written for the same checkpoint file, protocol and
    recogniser config (its weights included: the replay subtracts them), else recorded and written there,
    so a wider grid costs no second re-scoring."""
    import pickle

    from tqdm import tqdm

    from model.evaluation.ground_truth import ground_truth
    from model.evaluation.runner import evaluate_scorer
    from model.evaluation.scorers import NetworkScorer
    from model.recognition import profile_config

    gt = ground_truth(seq, config, cache)
    base = NetworkScorer(model, seq, config)
    recognizer_config: RecognizerConfig = profile_config("default", {"verify_top": 0})
    key = {"checkpoint": model_digest, "config": repr(config),
           "frames": len(seq), "recognizer": recognizer_config.model_dump_json()}
    recording = RecordingScorer(base, recognizer_config, "default", check_every=check_every)
    held = pickle.loads(records.read_bytes()) if records is not None and records.exists() else None
    if held is not None and held["key"] == key:
        recording.records = held["records"]
        own = ReplayedScorer(recording, recognizer_config.descriptor_weight, recognizer_config.bev_weight)
        recorded = evaluate_scorer(own, seq, gt, config, with_yaw=False)
    else:
        with tqdm(total=len(seq), desc=f"re-score {seq.name}", unit="query") as bar:
            recording.progress = bar
            recorded = evaluate_scorer(recording, seq, gt, config, with_yaw=False)
        if records is not None:
            records.write_bytes(pickle.dumps({"key": key, "records": recording.records}))
    rows = []
    for dw, bw in grid:
        result = evaluate_scorer(ReplayedScorer(recording, dw, bw), seq, gt, config, with_yaw=False,
                                 progress=False)
        rows.append({"descriptor_weight": dw, "bev_weight": bw, "recall_at_1": result.recall_at_1,
                     "correct": sum(r["correct"] for r in result.top1 if r["has_match"]),
                     "queries": result.queries_with_match})
    return {"sequence": seq.name, "recorded_recall_at_1": recorded.recall_at_1, "checked": recording.checked,
            "rows": rows}


def main(argv: list[str] | None = None) -> None:
    from model.evaluation.protocol import EvalConfig
    from model.scan_cache import cache_sequence, find_sequences

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--checkpoint", type=Path, required=True)
    ap.add_argument("--split", action="append", required=True, help="dataset root (sequences/NN), repeatable")
    ap.add_argument("--criterion", default="overlap")
    ap.add_argument("--distance-threshold", type=float, default=4.0)
    ap.add_argument("--exclusion", type=int, default=100)
    ap.add_argument("--descriptor-weights", default=",".join(map(str, DEFAULT_DESCRIPTOR_WEIGHTS)))
    ap.add_argument("--bev-weights", default=",".join(map(str, DEFAULT_BEV_WEIGHTS)))
    ap.add_argument("--check-every", type=int, default=DEFAULT_CHECK_EVERY, help="0 = no check")
    ap.add_argument("--cache", type=Path, default=Path("runs/cache"))
    ap.add_argument("--out", type=Path, default=None, help="also write the sweep as JSON here")
    ap.add_argument("--records", type=Path, default=None, help="keep each sequence's re-scored candidates in "
                    "this folder and reuse them on a rerun (same checkpoint and protocol)")
    args = ap.parse_args(argv)

    import hashlib

    from model.checkpoint import load_model

    model = load_model(args.checkpoint)
    digest = hashlib.sha256(args.checkpoint.read_bytes()).hexdigest()
    config = EvalConfig(exclusion=args.exclusion, criterion=args.criterion,
                        distance_threshold=args.distance_threshold)
    grid = [(float(d), float(b)) for b in args.bev_weights.split(",")
            for d in args.descriptor_weights.split(",")]
    sequences = []
    for split in args.split:
        for seq_dir in find_sequences(split):
            seq = cache_sequence(seq_dir, model.spec, args.cache)
            records = None
            if args.records is not None:
                args.records.mkdir(parents=True, exist_ok=True)
                records = args.records / (str(seq_dir.resolve()).strip("/").replace("/", "_") + ".pkl")
            found = sweep_sequence(seq, config, model, digest, args.cache, grid, args.check_every, records)
            found["split"] = str(seq_dir)
            sequences.append(found)
            print(f"{seq_dir}: recorded Recall@1 {found['recorded_recall_at_1']:.4f}, "
                  f"{found['checked']} queries checked against the recogniser")
    header = "descriptor_w  bev_w  " + "  ".join(f"{i:>12d}" for i in range(len(sequences))) + "      mean"
    print(header)
    for k, (dw, bw) in enumerate(grid):
        cells = [s["rows"][k] for s in sequences]
        mean = float(np.mean([c["recall_at_1"] for c in cells]))
        print(f"{dw:12g}  {bw:5g}  " + "  ".join(f"{c['correct']:>5d}/{c['queries']:<6d}" for c in cells)
              + f"  {mean:.4f}")
    if args.out:
        args.out.write_text(json.dumps({"checkpoint": str(args.checkpoint), "criterion": args.criterion,
                                        "exclusion": args.exclusion, "sequences": sequences}, indent=1))


if __name__ == "__main__":
    main()
