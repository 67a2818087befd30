"""Place-recognition evaluation in the protocol of OverlapTransformer's KITTI 00 test.

For every frame ``i`` of a sequence, the database is the earlier frames outside an exclusion window,
``j < i - exclusion`` (100 frames by default) and, with ``exclude_path_m``, more than that many metres of
driven path before it (a real recording can stand still for longer than any frame window). A database
frame is a true match when its ground-truth overlap with the query (Eq. 10) exceeds 0.3, or, with
``criterion="distance"``, when it lies within 4 m.
A query *counts* for Recall@N when its database holds at least one true match; every query with a
non-empty database takes part in the precision-recall curve (a confident wrong top-1 on a query with no
revisit is a false positive). Methods are compared on exactly the same queries and databases.

A method is a :class:`Scorer`: ``scores(i, db) -> similarity of query i to each database frame`` (higher =
more similar), or a :class:`Ranker` (``rank(i, db, depth)``: the recogniser's own order), and optionally
``yaw_many(pairs)`` for the relative-yaw error of correct top-1 matches.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np

from model.overlap import DEFAULT_DELTA
from model.scan_cache import CachedSequence

CRITERIA = ("overlap", "distance")


@dataclass(frozen=True)
class EvalConfig:
    """The protocol's knobs.

    Args:
        exclusion: database frames must be more than this many frames before the query.
        criterion: "overlap" (Over() > overlap_threshold) or "distance" (within distance_threshold m).
        max_pair_distance: frames farther apart than this (m) count as overlap 0 without computing it.
            None = the exact bound 2 * max_range + delta. The default, 80 m, was measured on the val split
            (HDL-64E, 64x900): of 200 random pairs at 80-120 m none exceeded 0.3 (max 0.17), of 200 at
            60-80 m one did (0.301), while at 30-40 m 79 % did (flat ground overlaps from afar).
        top_n: AR@1..top_n are reported.
        rotate_queries: roll every query range image by a random number of columns (random yaw).
        seed: seed of the random query rotations.
        exclude_path_m: database frames must also lie more than this many metres of driven path (the sum
            of the steps between poses) before the query; 0 = the frame window alone.
    """

    exclusion: int = 100
    criterion: str = "overlap"
    overlap_threshold: float = 0.3
    distance_threshold: float = 4.0
    delta: float = DEFAULT_DELTA
    max_pair_distance: float | None = 80.0
    top_n: int = 10
    rotate_queries: bool = False
    seed: int = 0
    exclude_path_m: float = 0.0

    def __post_init__(self) -> None:
        if self.criterion not in CRITERIA:
            raise ValueError(f"criterion must be one of {CRITERIA}, got {self.criterion!r}")
        if self.exclusion < 0 or self.top_n < 1 or not self.exclude_path_m >= 0:
            raise ValueError("exclusion and exclude_path_m must be >= 0 and top_n >= 1")


class Scorer(Protocol):
    name: str

    def scores(self, query: int, database: np.ndarray) -> np.ndarray:
        """Similarity of query frame ``query`` to each frame index in ``database`` (higher = closer)."""
        ...


class Ranker(Protocol):
    name: str

    def rank(self, query: int, database: np.ndarray, depth: int) -> tuple[np.ndarray, float]:
        """Positions in ``database`` of its best ``depth`` frames, best first, and the top's confidence."""
        ...


def path_lengths(poses: np.ndarray) -> np.ndarray:
    """``[N]`` metres driven from the first pose to each (the sum of the steps between positions)."""
    steps = np.linalg.norm(np.diff(np.asarray(poses)[:, :3, 3], axis=0), axis=1)
    return np.concatenate([[0.0], np.cumsum(steps)])


def database_of(query: int, config: EvalConfig, path: np.ndarray | None = None) -> np.ndarray:
    """The frames query ``query`` is searched against: ``j < query - exclusion`` and, with
    ``exclude_path_m`` (``path`` from ``path_lengths``), ``path[query] - path[j] > exclude_path_m``."""
    stop = max(0, query - config.exclusion)
    if config.exclude_path_m > 0:
        if path is None:
            raise ValueError("a path exclusion needs the path lengths")
        stop = min(stop, int(np.searchsorted(path, path[query] - config.exclude_path_m, side="left")))
    return np.arange(stop)


def query_shifts(seq: CachedSequence, config: EvalConfig) -> np.ndarray | None:
    """Random column shifts for the query images (random yaw), or None when queries are not rotated."""
    if not config.rotate_queries:
        return None
    return np.random.default_rng(config.seed).integers(0, seq.spec.width, len(seq))


def rolled(images: np.ndarray, shifts: np.ndarray | None, ids: np.ndarray) -> np.ndarray:
    batch = np.asarray(images[ids], dtype=np.float32)
    if shifts is None:
        return batch
    return np.stack([np.roll(img, int(s), axis=1) for img, s in zip(batch, shifts[ids], strict=True)])


# A revisit runs in reverse when the query's heading and that of its nearest earlier frame differ by more
# than this (deg): a street driven the other way (the sensor sees the same places mirrored in yaw).
REVERSE_HEADING_DEG: float = 90.0


def is_reverse_revisit(poses: np.ndarray, query: int, db: np.ndarray,
                       reverse_deg: float = REVERSE_HEADING_DEG) -> bool:
    """Whether query ``query`` revisits its place in reverse: its database frame ``db`` nearest in position
    faces more than ``reverse_deg`` away from it (headings from the poses seen from above)."""
    return faces_away(poses, query, nearest_frame(poses, query, db)[0], reverse_deg)


def faces_away(poses: np.ndarray, query: int, frame: int, reverse_deg: float = REVERSE_HEADING_DEG) -> bool:
    """Whether frame ``frame`` faces more than ``reverse_deg`` away from query ``query`` (seen from above)."""
    from model.metrics import relative_yaw_deg

    poses = np.asarray(poses, dtype=np.float64)
    return bool(abs(float(relative_yaw_deg(poses[query], poses[frame]))) > reverse_deg)


def nearest_frame(poses: np.ndarray, query: int, db: np.ndarray) -> tuple[int, float]:
    """The database frame nearest in position to query ``query`` and its distance (m)."""
    positions = np.asarray(poses)[:, :3, 3]
    distances = np.linalg.norm(positions[db] - positions[query], axis=1)
    best = int(np.argmin(distances))
    return int(db[best]), float(distances[best])
