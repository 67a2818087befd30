"""Does a bird's-eye-view registration that reaches further lift Recall@1% of the service order?

    python scripts/candidate_pool_study.py --split datasets/val_city --checkpoint runs/v6_shipped/cctnet.pt \
        --configs 75/25/2 --save runs/s15/s0.npz --save-only
    python -m scripts.bev_reach_study --split datasets/val_city --pools runs/s15/s0.npz \
        --save runs/s15/s0_bev.npz

The Recall@1% misses left in session 14 are distant revisits whose best true match stands 28-34 m away
(median), about where the BEV search of ``model/bev.py`` stops (shifts up to 30 m on grids of +-40 m). This
script takes the service's order as ``candidate_pool_study.py --save`` stored it (its candidates and their
alignment, ring-key and descriptor terms) and recomputes only the BEV term for every grid point ``R/S``
of ``--reaches``: grids of +-``R`` m, shifts up to ``S`` m (cell and yaw steps as the service's; ``R/S/Y``
also tries ``Y`` yaw steps over the turn instead of ``model.bev.YAW_STEPS``). Each
point's order is then rebuilt at the service's weights and place separation (``PoolScorer``) and scored
with the eval's protocol, one line per point. The correlations of one radius are computed once, at the
FFT size of its largest shift, and every shift limit is read from them (``peaks_by_reach``; without
wrap-around the values are those of ``model.bev.register`` at each point's own size, which
tests/test_bev.py checks). ``--save`` keeps the BEV terms in an .npz, ``--load`` reads one instead;
``--criterion distance`` scores the same orders against true matches within 4 m instead of Over() > 0.3;
``--rotate-queries`` reads pools saved with ``candidate_pool_study.py --rotate-queries`` and rolls each query
alike (the eval's random yaw).
"""

from __future__ import annotations

import argparse
import json
from dataclasses import replace
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from model.bev import BevConfig

DEFAULT_REACHES = "40/30,40/40,40/50,60/30,60/40,60/50"
PRE_SESSION_20_YAW_STEPS = 36  # what pools files that record no yaw steps were scored with


def parse_reaches(text: str) -> list[tuple[float, float, int]]:
    """``R/S[/Y],...``: grid radius and largest shift, metres, and the yaw steps (``model.bev.YAW_STEPS``
    when left out)."""
    from model.bev import YAW_STEPS

    reaches = []
    for item in text.split(","):
        values = item.split("/")
        if len(values) not in (2, 3):
            raise ValueError(f"a reach is R/S or R/S/Y, got {item!r}")
        yaw_steps = int(values[2]) if len(values) == 3 else YAW_STEPS
        reaches.append((float(values[0]), float(values[1]), yaw_steps))
    return reaches


def reach_label(radius_m: float, shift_m: float, yaw_steps: int | None = None) -> str:
    """``R/S``, or ``R/S/Y`` where the yaw steps are not the service's."""
    from model.bev import YAW_STEPS

    label = f"{radius_m:g}/{shift_m:g}"
    return label if yaw_steps in (None, YAW_STEPS) else f"{label}/{yaw_steps}"


def stored_reach_label(bev_reach: np.ndarray) -> str:
    """The label of the reach a pools file records: ``[R, S]`` (before session 20, 36 yaw steps) or
    ``[R, S, Y]``."""
    values = [float(v) for v in bev_reach]
    yaw_steps = int(values[2]) if len(values) == 3 else PRE_SESSION_20_YAW_STEPS
    return reach_label(values[0], values[1], yaw_steps)


def peaks_by_reach(query_xy: np.ndarray, candidate_grids: np.ndarray, config: BevConfig,
                   shifts_m: list[float]) -> np.ndarray:
    """``[len(shifts_m), N]``: for each shift limit (at most ``config.max_shift_m``), the score
    ``model.bev.register`` gives each candidate grid with that limit: the best normalised correlation over
    the yaws and the shifts within it, at least 0."""
    import torch

    from model.bev import searched_shifts, yaw_correlations

    if max(shifts_m) > config.max_shift_m:
        raise ValueError(f"shift limits {shifts_m} exceed the config's {config.max_shift_m} m")
    lags = searched_shifts(config)
    distance = np.hypot(lags[:, 0], lags[:, 1]) * config.cell_m
    masks = [torch.as_tensor(np.nonzero(distance <= s)[0]) for s in shifts_m]
    best = torch.full((len(shifts_m), len(candidate_grids)), -np.inf)
    for corr in yaw_correlations(query_xy, candidate_grids, config):
        for i, mask in enumerate(masks):
            best[i] = torch.maximum(best[i], corr[:, mask].max(dim=1).values)
    return np.maximum(best.numpy().astype(np.float64), 0.0)


def bev_terms(seq, pools: dict, reaches: list[tuple[float, float, int]],
              query_columns: np.ndarray | None = None) -> dict[str, dict[int, np.ndarray]]:
    """Per reach label, per query: the BEV score of each of the query's stored candidates (``union``).
    ``query_columns`` rolls each query's image by that many columns first
    (``model.evaluate.query_shifts``)."""
    from tqdm import tqdm

    from model.bev import BevConfig, occupancy, raised_points

    by_search: dict[tuple[float, int], list[float]] = {}
    for radius, shift, yaw_steps in reaches:
        by_search.setdefault((radius, yaw_steps), []).append(shift)
    configs = {key: replace(BevConfig(), radius_m=key[0], yaw_steps=key[1], max_shift_m=max(shifts))
               for key, shifts in by_search.items()}
    grids: dict[float, dict[int, np.ndarray]] = {radius: {} for radius, _ in configs}
    points: dict[int, np.ndarray] = {}

    def raised(frame: int) -> np.ndarray:
        if frame not in points:
            points[frame] = raised_points(np.asarray(seq.ranges[frame]), seq.spec, BevConfig().raised_m)
        return points[frame]

    def raised_query(frame: int) -> np.ndarray:
        if query_columns is None:
            return raised(frame)
        image = np.roll(np.asarray(seq.ranges[frame]), int(query_columns[frame]), axis=1)
        return raised_points(image, seq.spec, BevConfig().raised_m)

    out: dict[str, dict[int, np.ndarray]] = {reach_label(*reach): {} for reach in reaches}
    for query in tqdm(sorted(pools), desc="BEV reach", unit="query"):
        union = pools[query]
        query_xy = raised_query(query)
        for (radius, yaw_steps), config in configs.items():
            held = grids[radius]  # a grid depends on the radius (and cell) only, not on the yaw steps
            for frame in (int(f) for f in union):
                if frame not in held:
                    held[frame] = occupancy(raised(frame), config)
            stacked = np.stack([held[int(f)] for f in union])
            scores = peaks_by_reach(query_xy, stacked, config, by_search[(radius, yaw_steps)])
            for shift, row in zip(by_search[(radius, yaw_steps)], scores, strict=True):
                out[reach_label(radius, shift, yaw_steps)][query] = row
    return out


def main() -> None:
    from model.evaluate import CRITERIA, EvalConfig, ground_truth, query_shifts
    from model.rerank import BEV_WEIGHT, DESCRIPTOR_WEIGHT, MIN_SEPARATION_M, RING_KEY_WEIGHT
    from model.scan_cache import cache_sequence, find_sequences
    from model.train import resolve_spec
    from scripts.candidate_pool_study import TERMS, evaluate_rows

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--split", required=True)
    ap.add_argument("--pools", type=Path, required=True,
                    help="candidate_pool_study.py --save of one configuration")
    ap.add_argument("--reaches", default=DEFAULT_REACHES, help="R/S,...: grid radius / largest shift, m")
    ap.add_argument("--cache", default="runs/cache")
    ap.add_argument("--exclusion", type=int, default=EvalConfig().exclusion)
    ap.add_argument("--criterion", choices=CRITERIA, default=EvalConfig().criterion,
                    help="a true match: Over() > 0.3 (overlap) or within 4 m (distance)")
    ap.add_argument("--rotate-queries", action="store_true", help="the pools were saved with "
                    "candidate_pool_study.py --rotate-queries: roll each query alike (the eval's random yaw)")
    ap.add_argument("--save", type=Path, help="the BEV terms of every reach, .npz")
    ap.add_argument("--load", type=Path, help="read the BEV terms from an .npz of --save instead")
    ap.add_argument("--save-only", action="store_true", help="score nothing yet (with --save): for a split "
                    "that is to be scored only after a decision")
    ap.add_argument("--out", type=Path, help="a JSON summary")
    ap.add_argument("--top1", type=Path, help="JSON of --top1-reach's top-1 rows (scripts/bev_yaw_study.py)")
    ap.add_argument("--top1-reach", help="R/S; the service's reach (model.bev) by default")
    args = ap.parse_args()

    config = EvalConfig(exclusion=args.exclusion, criterion=args.criterion,
                        rotate_queries=args.rotate_queries)
    seq = cache_sequence(find_sequences(args.split)[0], resolve_spec("HDL-64E"), args.cache, progress=False)
    gt = ground_truth(seq, config, Path(args.cache), progress=False)
    arrays = np.load(args.pools)
    if len(arrays["labels"]) != 1:
        raise SystemExit(f"{args.pools} holds {len(arrays['labels'])} configurations; save one (--configs)")
    queries = [int(q) for q in arrays["queries"]]
    reaches = parse_reaches(args.reaches)
    labels = [reach_label(*reach) for reach in reaches]
    if args.load:
        saved = np.load(args.load)
        bev = {label: {q: saved[f"bev_{label}_{q}"] for q in queries} for label in labels}
    else:
        bev = bev_terms(seq, {q: arrays[f"union_{q}"] for q in queries}, reaches, query_shifts(seq, config))
        if args.save:
            args.save.parent.mkdir(parents=True, exist_ok=True)
            np.savez_compressed(args.save, **{f"bev_{label}_{q}": bev[label][q] for label in labels
                                              for q in queries})
        if args.save_only:
            return
    # the stored BEV term was computed at the reach candidate_pool_study.py records (the service's then): the
    # recomputed one must match it (files written before session 15 record none, and before session 20 no
    # yaw steps: theirs were 36)
    stored_reach = stored_reach_label(arrays["bev_reach"]) if "bev_reach" in arrays.files else None
    if stored_reach in bev:
        gap = max(float(np.max(np.abs(bev[stored_reach][q] - arrays[f"term_bev_{q}"]), initial=0.0))
                  for q in queries)
        print(f"{stored_reach}: largest difference from the stored BEV term {gap:.2e}", flush=True)
    stored = {}
    for label in labels:
        stored[label] = {}
        for q in queries:
            terms = {t: arrays[f"term_{t}_{q}"] for t in TERMS}
            terms["bev"] = bev[label][q]
            stored[label][q] = (arrays[f"descriptor_{q}"], arrays[f"union_{q}"], terms, arrays[f"top_0_{q}"])
    weights = (RING_KEY_WEIGHT, DESCRIPTOR_WEIGHT, BEV_WEIGHT)
    rows = evaluate_rows(seq, gt, config, stored, labels, [weights], MIN_SEPARATION_M)
    if args.top1:
        from model.bev import MAX_SHIFT_M, RADIUS_M

        chosen = args.top1_reach or reach_label(RADIUS_M, MAX_SHIFT_M)
        args.top1.write_text(json.dumps(next(r["top1"] for r in rows if r["config"] == chosen)))
    for row in rows:
        row["reach"] = row.pop("config")
        del row["top1"]
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps({"split": args.split, "pools": str(args.pools),
                                        "criterion": args.criterion, "rotate_queries": args.rotate_queries,
                                        "place_separation_m": MIN_SEPARATION_M, "service_weights": weights,
                                        "rows": rows}, indent=1))


if __name__ == "__main__":
    main()
