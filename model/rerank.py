"""Second retrieval stage (beyond the paper): re-rank the descriptor's best candidates by range alignment.

CCTNet's descriptor finds the right neighbourhood but ranks poorly within it (docs/evaluation.md: Recall@1
0.13 on val with the 4 m criterion, against 0.53 with the overlap criterion). A range image rotates with the
scan as a pure column shift, so two scans from nearly the same place align, after the right shift, much
better than two scans 20 m apart. The stage:

1. take the ``candidates`` most similar keyframes by descriptor;
2. circularly cross-correlate the query's range image with each candidate's, over all column shifts
   (``model.yaw.estimate_yaw_batch`` on the images themselves, rows as channels, FFT, O(H W log W) each);
3. order the candidates by the correlation peak; the peak's shift is the relative yaw.

On the validation split (where the pooling below was chosen), with the shipped model and 50 candidates:
Recall@1 0.527 -> 0.650 (overlap criterion) and 0.130 -> 0.540 (4 m criterion); aligning against every
database frame instead of the descriptor's top 50 (unpooled) gave 0.596, so the two stages do better
together than either alone. The service re-ranks ``RERANK_CANDIDATES`` (``CCTNET_RERANK_CANDIDATES``,
chosen on the val_city towns) with the further terms below; docs/evaluation.md has the test-split figures
of that order ("Results on the simulated test split").
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from model.yaw import estimate_yaw_batch

if TYPE_CHECKING:
    from model.range_image import LidarSpec

# Ranges are correlated as metres; empty pixels (model.range_image.INVALID_RANGE, -1) count as 0 m.
EMPTY_AS: float = 0.0
# Images are averaged over blocks of ROW_POOL beams x COLUMN_POOL columns before the correlation (64 x 900 ->
# 16 x 450). On val (50 candidates, overlap criterion) Recall@1 was 0.647 unpooled and 0.650 pooled, and the
# alignment took 28.6 instead of 75.7 ms per query (python -m bench.rerank, 2 busy cores); 8 x 2 gave 0.634.
ROW_POOL: int = 4
COLUMN_POOL: int = 2
# Optional ring-key term: fused score = alignment - RING_KEY_WEIGHT * d / RING_KEY_SCALE,
# where d is the Euclidean distance of Scan Context ring keys (ScanContext.ring_keys, the mean over
# azimuth of each 4 m ring's maximum height: order-free). RING_KEY_SCALE is the median d between val
# queries and their 50 candidates (shipped model); the weight was picked on val from 0.25 / 0.5 / 1.0
# (Recall@1 0.684 / 0.711 / 0.703, against 0.650 for the alignment alone).
RING_KEY_WEIGHT: float = 0.5
RING_KEY_SCALE: float = 1.15
# Descriptor term: the fused score gains DESCRIPTOR_WEIGHT * s, s the candidate's descriptor
# similarity (Eq. 11). The ring-key candidates bring in frames that align well but that the network finds
# unlike the query; among candidates that BEV scores alike (below), the network's similarity breaks the tie.
# BEV term: the fused score gains BEV_WEIGHT * b, b the bird's-eye-view registration score of query and
# candidate (model/bev.py, in [0, 1]). It sees crossing revisits 20 m from the earlier pass, which
# range-image alignment cannot. At 100 it decides the order and the other terms only break near-ties.
# The weight before, 2, was chosen (against 100 too) before the distinct candidates and the nearest-agreeing
# placement below existed; with them, BEV deciding wins on the same grid towns. The two were chosen
# together, for training stage 3's model (git 7d7c3d7:model/weights/cctnet.pt) and stage 4's (git
# 56cf9bf:model/weights/candidates/cctnet_ranked.pt), by the mean Recall@1 over val_city seeds 0-2
# (`python -m bench.fusion_weights
# --checkpoint CKPT --split datasets/val_city_0 --split datasets/val_city_1 --split datasets/val_city_2`,
# towns from `cctnet sim --preset val_city --seed S`), with descriptor weights 0-20 and BEV weights 1-1000:
# stage 3's model 0.9234 -> 0.9469 from (0.3, 2), on a plateau from 100 up; stage 4's 0.9239 -> 0.9439, the
# best pair that keeps the generalise/val worlds at 112 of 113 within 4 m. Kept because stage 3's model won
# on two fresh towns (seeds 3 and 4: 0.9307 -> 0.9509). Not chosen again for the shipped stage-6 model.
DESCRIPTOR_WEIGHT: float = 2.0
BEV_WEIGHT: float = 100.0
# Where the BEV term is computed, a hit's yaw is the alignment's unless BEV's own yaw (model/bev.py, 5 deg
# steps) differs from it by more than YAW_SWITCH_DEG; then it is BEV's: on crossing revisits the range
# images do not align and the alignment's yaw is noise. Chosen on val_city seeds 0-2, with BEV's yaw in
# 10 deg steps, from 5 / 10 / 15 / 20 / 30 / 45 / 90 (mean yaw error of correct matches 4.71 -> 0.97 deg).
YAW_SWITCH_DEG: float = 5.0
# Distinct places first (``distinct_places``): a hit within MIN_SEPARATION_M of a better kept hit moves
# behind every kept one. Chosen from 2 / 5 / 10 / 15 / 20 / 30 / 50 / 70 / 100 m by the mean
# Recall@1% over val_city seeds 0-2 in the service order (0.9191 -> 0.9517) and kept because it won on the
# fresh seeds 3 and 4 (0.9230 -> 0.9441, AR@5 0.9248 -> 0.9510).
MIN_SEPARATION_M: float = 50.0
# Distinct candidates: with a candidate separation, the descriptor's candidates are the first of
# ``distinct_places`` over its best CANDIDATE_POOL_FACTOR times as many frames. 4 x 50 = 200 covers the
# descriptor rank (59th-224th) of most true matches that its top 50 missed on val_city seed 0.
CANDIDATE_POOL_FACTOR: int = 4
# Chosen from 2 / 5 / 10 m at the 50 m final separation by the mean Recall@1% over val_city seeds 0-2
# (0.9517 -> 0.9522, tied with 5 m) and kept because it won on seeds 3 and 4 (0.9441 -> 0.9573, mean Recall@1
# 0.9138 -> 0.9161).
CANDIDATE_SEPARATION_M: float = 2.0
# How many candidates the descriptor gives the second stage (the service's CCTNET_RERANK_CANDIDATES), and
# the ring-key candidates as distinct places too: the first of
# ``distinct_places`` over the CANDIDATE_POOL_FACTOR times as many nearest by ring key. Chosen together
# (N / M / S grid) by the mean Recall@1% over val_city seeds 0-2 (0.9522 -> 0.9558) and kept because they
# won on seeds 3 and 4 (0.9573 -> 0.9583, mean Recall@1 0.9161 -> 0.9177).
RERANK_CANDIDATES: int = 75
RING_KEY_SEPARATION_M: float = 2.0
# The nearest agreeing frame first (``nearest_agreeing``): the top spot goes to the candidate
# standing nearest where the top hit's BEV registration places the query, among those whose registrations
# place it within NEAREST_TOLERANCE_M of there. Chosen from 2 / 4 / 8 m by Recall@1 with the 4 m criterion on
# val_city seed 0 (0.9032 -> 0.9810; the overlap criterion's metrics unchanged) and kept because it won on
# seed 1 too (0.8267 -> 0.9574, the overlap criterion's unchanged).
NEAREST_TOLERANCE_M: float = 8.0
# The heading check: a candidate agrees only if its registration also turns the query to within this many
# degrees of the top hit's heading (four of BEV's 5 deg yaw steps; the figures that follow were measured
# with 10 deg steps); 180 = the placement alone. With the placement alone the mean yaw error of the correct
# top-1s rose on seed 1 (0.93 -> 1.11 deg); with the heading checked it fell on both seeds (0.40 -> 0.34,
# 0.93 -> 0.87 deg) and the 4 m Recall@1 kept its gain (0.9810, 0.9560).
NEAREST_HEADING_TOLERANCE_DEG: float = 20.0


def alignment_input(range_images: np.ndarray, row_pool: int = 1, column_pool: int = 1) -> np.ndarray:
    """Range images ``[..., H, W]`` as correlated: float32 metres, empty pixels set to ``EMPTY_AS``, averaged
    over blocks of ``row_pool`` x ``column_pool`` pixels. Rows that do not fill a block are dropped; a
    ``column_pool`` that does not divide W is replaced by 1, since a column shift must stay a whole shift."""
    images = np.asarray(range_images, dtype=np.float32)
    images = np.where(images > 0, images, np.float32(EMPTY_AS)).astype(np.float32)
    height, width = images.shape[-2:]
    rows = max(1, min(row_pool, height))
    cols = column_pool if column_pool >= 1 and width % column_pool == 0 else 1
    if rows == 1 and cols == 1:
        return images
    # Summed one axis at a time: numpy's mean over two strided axes at once took 3 times as long.
    bands, lead = height // rows, images.shape[:-2]
    summed = images[..., : bands * rows, :].reshape(*lead, bands, rows, width).sum(axis=-2)
    summed = summed.reshape(*lead, bands, width // cols, cols).sum(axis=-1)
    return (summed / np.float32(rows * cols)).astype(np.float32)


def align(query_range: np.ndarray, candidate_ranges: np.ndarray, row_pool: int = ROW_POOL,
          column_pool: int = COLUMN_POOL) -> tuple[np.ndarray, np.ndarray]:
    """Relative yaw (degrees, the convention of ``model.yaw.estimate_yaw``) and alignment score of the query
    range image ``[H, W]`` against each candidate ``[N, H, W]``; the score is the normalised circular
    cross-correlation at its peak, in [-1, 1]. The yaw's resolution is ``column_pool`` columns, refined
    below that by the parabola through the peak."""
    query_range, candidate_ranges = np.asarray(query_range), np.asarray(candidate_ranges)
    if query_range.ndim != 2 or candidate_ranges.ndim != 3 or candidate_ranges.shape[1:] != query_range.shape:
        raise ValueError(f"expected query [H, W] and candidates [N, H, W], got {query_range.shape}, "
                         f"{candidate_ranges.shape}")
    if len(candidate_ranges) == 0:
        return np.zeros(0), np.zeros(0)
    return estimate_yaw_batch(alignment_input(query_range, row_pool, column_pool),
                              alignment_input(candidate_ranges, row_pool, column_pool))


def fused_score(alignment: np.ndarray, ring_key_distance: np.ndarray,
                weight: float = RING_KEY_WEIGHT, scale: float = RING_KEY_SCALE) -> np.ndarray:
    """Alignment peak minus the scaled ring-key distance: higher is better, as for ``align``'s score."""
    return np.asarray(alignment, dtype=np.float64) - weight * np.asarray(ring_key_distance) / scale


def with_descriptor(score: np.ndarray, similarity: np.ndarray,
                    weight: float = DESCRIPTOR_WEIGHT) -> np.ndarray:
    """A re-ranking score plus ``weight`` times the candidate's descriptor similarity (Eq. 11, in [0, 1])."""
    return np.asarray(score, dtype=np.float64) + weight * np.asarray(similarity, dtype=np.float64)


def with_bev(score: np.ndarray, bev_score: np.ndarray, weight: float = BEV_WEIGHT) -> np.ndarray:
    """A re-ranking score plus ``weight`` times the candidate's BEV registration score (model/bev.py)."""
    return np.asarray(score, dtype=np.float64) + weight * np.asarray(bev_score, dtype=np.float64)


def with_verified(score: np.ndarray, verified: np.ndarray, weight: float) -> np.ndarray:
    """A re-ranking score plus ``weight`` times the candidate's verified overlap (``model.verify``: Over() of
    Eq. (10) of the raised pixels under the pose its BEV registration found, in [0, 1])."""
    return np.asarray(score, dtype=np.float64) + weight * np.asarray(verified, dtype=np.float64)


def combined_yaw(alignment_yaw_deg: np.ndarray, bev_yaw_deg: np.ndarray,
                 switch_deg: float = YAW_SWITCH_DEG) -> np.ndarray:
    """Per candidate, the alignment's yaw, or BEV's (``BevMatch.relative_yaw_deg``, the same convention)
    where the two differ by more than ``switch_deg`` degrees (180 or more: the alignment's always)."""
    from model.metrics import yaw_errors

    alignment_yaw_deg = np.asarray(alignment_yaw_deg, dtype=np.float64)
    bev_yaw_deg = np.asarray(bev_yaw_deg, dtype=np.float64)
    return np.where(yaw_errors(alignment_yaw_deg, bev_yaw_deg) > switch_deg, bev_yaw_deg, alignment_yaw_deg)


def distinct_kept(positions: np.ndarray, min_separation_m: float) -> np.ndarray:
    """Which of n hits, best first at map ``positions`` (n, 2 or 3), stand for a place of their own.

    Greedy non-maximum suppression over space: walking down the order, a hit is kept when it lies more than
    ``min_separation_m`` from every hit kept before it. The best hit is always kept; a position with NaNs
    (unknown) suppresses nothing and is kept. ``min_separation_m <= 0`` keeps all.
    """
    positions = np.asarray(positions, dtype=np.float64)
    n = len(positions)
    kept = np.ones(n, dtype=bool)
    if min_separation_m <= 0 or n < 2:
        return kept
    # spared[i, j]: a kept hit i leaves hit j alone (j comes first, or lies beyond the separation; NaN
    # distances compare False, so they spare)
    distance = np.sqrt(((positions[:, None] - positions[None]) ** 2).sum(axis=-1))
    spared = ~(distance <= min_separation_m) | ~np.triu(np.ones((n, n), dtype=bool), k=1)
    for i in range(n):
        if kept[i]:
            np.logical_and(kept, spared[i], out=kept)
    return kept


def distinct_places(positions: np.ndarray, min_separation_m: float) -> np.ndarray:
    """A best-first order of hits with distinct places first: the indices of the hits that
    ``distinct_kept`` keeps, in their order, then the suppressed ones in theirs. Nothing is dropped and the
    best hit stays first. Why: the frames of one street lie a metre apart and score alike, so a top 10 made
    of ten frames of one wrong street hides the right place behind them; the map's own poses say which hits
    are one place."""
    kept = distinct_kept(positions, min_separation_m)
    return np.concatenate([np.flatnonzero(kept), np.flatnonzero(~kept)]).astype(np.int64)


def rerank_order(scores: np.ndarray) -> np.ndarray:
    """Indices that sort alignment scores best first (stable: ties keep the descriptor's order)."""
    return np.argsort(-np.asarray(scores, dtype=np.float64), kind="stable")


# Lateral views. Two passes along one street in opposite directions run in opposite lanes, so
# the scans are taken metres apart across the street, and a street looks nearly the same from either lane
# at either heading, so the alignment alone can choose a 0 deg shift for a reverse revisit whose true yaw is
# 180 deg. The query is therefore also seen from sensor positions moved sideways
# (``lateral_views``) and each candidate keeps its best alignment over those views, minus a penalty per
# metre of shift so that a large shift has to earn its place. Empty pixels that the moved viewpoint opens
# up between the reprojected points are filled from their neighbours (``fill_holes``).
HOLE_FILL_PASSES: int = 2
# The service's defaults (service/config.py), chosen on val_city seed 0 out of 17 variants (service-order
# Recall@1 0.8167 -> 0.8410) and kept because they beat the order without them on the two deciding towns:
# mean Recall@1 0.7911 -> 0.8326 (val_city_s1 0.757 -> 0.809, val_city_s2 0.825 -> 0.856). 3.6 m is twice
# the simulator's lane offset, and about one lane of a real road.
LATERAL_OFFSETS_M: tuple[float, ...] = (0.0, -3.6, 3.6)
LATERAL_PENALTY_PER_M: float = 0.005


def fill_holes(image: np.ndarray, passes: int = HOLE_FILL_PASSES) -> np.ndarray:
    """Range image ``[H, W]`` whose empty pixels (<= 0) next to a valid one (left, right: circular; up,
    down: not) take the closest such neighbour's range, repeated ``passes`` times; wider gaps stay empty."""
    out = np.asarray(image, dtype=np.float32).copy()
    for _ in range(passes):
        empty = out <= 0
        if not empty.any():
            break
        valid_or_inf = np.where(empty, np.float32(np.inf), out)
        nearest = np.minimum(np.roll(valid_or_inf, 1, axis=1), np.roll(valid_or_inf, -1, axis=1))
        nearest[1:] = np.minimum(nearest[1:], valid_or_inf[:-1])
        nearest[:-1] = np.minimum(nearest[:-1], valid_or_inf[1:])
        fill = empty & np.isfinite(nearest)
        out[fill] = nearest[fill]
    return out


def lateral_views(image: np.ndarray, spec: LidarSpec, offsets_m: tuple[float, ...]) -> np.ndarray:
    """The scan of range image ``image`` ``[H, W]`` as a sensor moved ``offset`` metres along its own y axis
    (+y = left) would see it, for each offset: ``[len(offsets_m), H, W]``. An offset of 0 returns the image
    itself; the others reproject its points (``model.range_image.unproject`` / ``project``: the closest
    point wins each pixel) and fill small holes (``fill_holes``)."""
    from model.range_image import range_image, unproject

    image = np.asarray(image, dtype=np.float32)
    views = np.empty((len(offsets_m), *image.shape), dtype=np.float32)
    if any(offset != 0 for offset in offsets_m):
        points, _ = unproject(image, spec)
    for k, offset in enumerate(offsets_m):
        if offset == 0:
            views[k] = image
            continue
        moved = points - np.array([0.0, offset, 0.0])
        views[k] = fill_holes(range_image(moved, spec))
    return views


def check_lateral_offsets(offsets_m: tuple[float, ...]) -> tuple[float, ...]:
    """``offsets_m`` as floats, refused (ValueError) unless they are finite, distinct and include 0 (the
    scan as taken, so that a lateral search can only add views to ``align``'s)."""
    offsets = tuple(float(o) for o in offsets_m)
    if not all(np.isfinite(offsets)) or len(set(offsets)) != len(offsets) or 0.0 not in offsets:
        raise ValueError(f"lateral offsets must be distinct finite metres including 0, got {offsets_m}")
    return offsets


def parse_lateral_offsets(text: str) -> tuple[float, ...]:
    """``"0,-3.6,3.6"`` -> (0.0, -3.6, 3.6), checked by ``check_lateral_offsets``."""
    try:
        offsets = tuple(float(part) for part in text.split(",") if part.strip())
    except ValueError as exc:
        raise ValueError(f"lateral offsets must be a comma list of metres, got {text!r}") from exc
    return check_lateral_offsets(offsets)


def penalised(peak: np.ndarray, offset_m: np.ndarray, penalty_per_m: float) -> np.ndarray:
    """What a lateral view is ranked by: its alignment peak less ``penalty_per_m`` per metre of offset."""
    return np.asarray(peak, dtype=np.float64) - penalty_per_m * np.abs(np.asarray(offset_m, dtype=np.float64))


def align_lateral(query_range: np.ndarray, candidate_ranges: np.ndarray, spec: LidarSpec,
                  offsets_m: tuple[float, ...], penalty_per_m: float,
                  row_pool: int = ROW_POOL, column_pool: int = COLUMN_POOL
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``align`` over the query's ``lateral_views``: for each candidate, the yaw and the score of the view
    whose alignment peak minus ``penalty_per_m`` * |offset| is highest, and that offset (metres).
    ``offsets_m`` = (0,) is exactly ``align``."""
    offsets_m = check_lateral_offsets(offsets_m)
    candidate_ranges = np.asarray(candidate_ranges)
    if len(candidate_ranges) == 0:
        return np.zeros(0), np.zeros(0), np.zeros(0)
    query_range = np.asarray(query_range)
    if query_range.shape != candidate_ranges.shape[1:]:
        raise ValueError(f"expected candidates [N, {query_range.shape[0]}, {query_range.shape[1]}], got "
                         f"{candidate_ranges.shape}")
    return align_lateral_pooled(query_range, alignment_input(candidate_ranges, row_pool, column_pool), spec,
                                offsets_m, penalty_per_m, row_pool, column_pool)


def align_lateral_pooled(query_range: np.ndarray, candidate_inputs: np.ndarray, spec: LidarSpec,
                         offsets_m: tuple[float, ...], penalty_per_m: float,
                         row_pool: int = ROW_POOL, column_pool: int = COLUMN_POOL
                         ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``align_lateral`` with the candidates already pooled (``alignment_input(candidate_ranges, row_pool,
    column_pool)``, ``[N, h, w]``), as a keyframe cache holds them (service/alignment_cache.py): the same
    values, without re-reading or re-pooling the candidates' images."""
    offsets_m = check_lateral_offsets(offsets_m)
    candidate_inputs = np.asarray(candidate_inputs)
    if len(candidate_inputs) == 0:
        return np.zeros(0), np.zeros(0), np.zeros(0)
    from model.yaw import Spectra, correlate, yaw_of_correlation

    views = lateral_views(query_range, spec, offsets_m)
    pooled_views = [alignment_input(view, row_pool, column_pool) for view in views]
    if pooled_views[0].shape != candidate_inputs.shape[1:]:
        raise ValueError(f"expected pooled candidates [N, {pooled_views[0].shape[0]}, "
                         f"{pooled_views[0].shape[1]}], got {candidate_inputs.shape}")
    # the candidates' spectra once for every view (``model.yaw.Spectra``; the same values as
    # ``estimate_yaw_batch`` view by view)
    candidates = Spectra.of(candidate_inputs)
    yaws = np.empty((len(offsets_m), len(candidate_inputs)))
    scores = np.empty_like(yaws)
    for k, view in enumerate(pooled_views):
        corr = correlate(Spectra.of(view, query=True), candidates)
        yaws[k], scores[k] = yaw_of_correlation(np.atleast_2d(corr))
    offsets = np.asarray(offsets_m, dtype=np.float64)
    best = np.argmax(penalised(scores, offsets[:, None], penalty_per_m), axis=0)
    columns = np.arange(len(candidate_inputs))
    return yaws[best, columns], scores[best, columns], offsets[best]


def nearest_agreeing(best: int, candidate_xy: np.ndarray, placed_xy: np.ndarray, tolerance_m: float,
                     placed_heading_deg: np.ndarray | None = None,
                     heading_tolerance_deg: float | None = None) -> int:
    """The candidate that stands nearest where the ``best`` one's BEV registration places the query, among
    the candidates whose own registrations place it within ``tolerance_m`` of there (``best`` among them)
    and, with ``heading_tolerance_deg``, turn it to within that many degrees of the heading the best one's
    gives it (``placed_heading_deg``: the query's map heading by each registration).

    Why: the BEV term finds one place from any frame within its shift reach, so the best-scored frame of a
    street need not be the one nearest the query; the registrations' shifts say which one is
    (``model.bev.placed_query_xy``). ``candidate_xy`` and ``placed_xy``: ``[N, 2]`` map positions."""
    from model.metrics import yaw_errors

    candidate_xy = np.asarray(candidate_xy, dtype=np.float64)
    placed_xy = np.asarray(placed_xy, dtype=np.float64)
    target = placed_xy[best]
    if not np.all(np.isfinite(target)):
        return best
    agree = np.linalg.norm(placed_xy - target, axis=1) <= tolerance_m
    if heading_tolerance_deg is not None:
        if placed_heading_deg is None:
            raise ValueError("a heading tolerance needs the placed headings")
        headings = np.asarray(placed_heading_deg, dtype=np.float64)
        agree &= yaw_errors(headings, np.full(len(headings), headings[best])) <= heading_tolerance_deg
    agree[best] = True
    distance = np.where(agree, np.linalg.norm(candidate_xy - target, axis=1), np.inf)
    return int(np.argmin(distance))
