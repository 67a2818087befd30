"""What the recogniser sees of a map: two small interfaces, and what it is given and gives back.

The service implements them over its FAISS index and keyframe store (service/search.py), the offline
evaluation over arrays in memory (``model.recognition.memory``). Neither HTTP nor storage is visible here.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Protocol

import numpy as np

if TYPE_CHECKING:
    from model.bev import BevConfig
    from model.range_image import LidarSpec


class DescriptorIndex(Protocol):
    """The map's descriptors, with one query's filters (session, time, ids, pose prior and radius, least
    similarity) already bound: every keyframe it returns passed them."""

    def search(self, descriptor: np.ndarray, k: int) -> list[tuple[int, float]]:
        """Up to ``k`` (keyframe id, Eq. 11 similarity in [0, 1]), most similar first."""
        ...

    def ring_key_neighbours(self, query_key: np.ndarray, descriptor: np.ndarray, count: int,
                            skip: set[int]) -> list[tuple[int, float]]:
        """Up to ``count`` (keyframe id, similarity) nearest to ``query_key`` by ring-key distance, nearest
        first, leaving out ``skip`` and keyframes without a key."""
        ...


class KeyframeSource(Protocol):
    """Per-keyframe data by id. A keyframe deleted meanwhile is missing from a dict answer and has a NaN
    row in an array answer."""

    def range_images(self, ids: list[int]) -> dict[int, np.ndarray | None]:
        """Range images ``[H, W]`` float32 as stored; None for a keyframe kept without one."""
        ...

    def column_features(self, ids: list[int]) -> dict[int, np.ndarray]:
        """Column features ``[C, W]`` (for the yaw of descriptor-ordered hits)."""
        ...

    def ring_keys(self, ids: list[int]) -> np.ndarray | None:
        """Ring keys ``[len(ids), rings]`` with NaN rows where unknown; None when the map holds none."""
        ...

    def planar_poses(self, ids: list[int]) -> np.ndarray:
        """Poses ``[len(ids), 4, 4]``: map position and the x, y block of the rotation."""
        ...

    def alignment_inputs(self, ids: list[int], shape: tuple[int, int], row_pool: int,
                         column_pool: int) -> dict[int, np.ndarray | None]:
        """The keyframes' range images pooled for the alignment (``model.rerank.alignment_input(image,
        row_pool, column_pool)``), held ones where the source keeps them, the others read and pooled; None
        for a keyframe kept without a range image or with one of another ``shape`` than ``[H, W]``."""
        ...

    def bev_grids(self, ids: list[int], images_of: Callable[[list[int]], list[np.ndarray]], spec: LidarSpec,
                  config: BevConfig) -> np.ndarray:
        """0/1 occupancy grids ``[len(ids), cells, cells]`` of those keyframes: held ones where the source
        keeps them, the others built (``model.recognition.rescoring.bev_grid``) from their range images,
        ``images_of(the ids to build)``."""
        ...


@dataclass(frozen=True)
class Query:
    """One embedded scan: its range image ``[H, W]`` in the map's geometry, descriptor and column features
    (None where the caller has none: the descriptor order's yaw then needs ``yaw=False``)."""

    image: np.ndarray
    descriptor: np.ndarray
    spec: LidarSpec
    features: np.ndarray | None = None


@dataclass(frozen=True)
class Verification:
    """A hit's geometric verification (``model.recognition.verification``).

    ``pose`` ``[4, 4]`` is keyframe_T_query: the query's sensor in the keyframe's sensor frame (a point of
    the query's scan ``p`` lies at ``pose @ p`` in the keyframe's). ``information`` ``[6, 6]`` is the
    registration's Gauss-Newton Hessian in the order tx, ty, tz, rx, ry, rz (a right perturbation of
    ``pose``); it counts every correspondence as independent, so it is confident rather than calibrated.
    ``fitness_rmse_m`` is the RMSE (m) of the inlier correspondences, ``overlap`` the share of the query's
    ``points`` raised points with a keyframe point within the inlier distance (``inliers`` of them).
    ``accept_score`` is what ``accepted`` compares with the threshold: the overlap where the registration
    converged, the query has enough raised points and the registered planar offset is within
    ``accept_max_offset_m``, else 0."""

    pose: np.ndarray
    information: np.ndarray
    fitness_rmse_m: float
    overlap: float
    inliers: int
    points: int
    converged: bool
    accept_score: float
    accepted: bool

    @property
    def position(self) -> tuple[float, float, float]:
        return tuple(float(v) for v in self.pose[:3, 3])  # type: ignore[return-value]

    @property
    def quaternion_xyzw(self) -> tuple[float, float, float, float]:
        from scipy.spatial.transform import Rotation

        return tuple(float(v) for v in Rotation.from_matrix(self.pose[:3, :3]).as_quat())  # type: ignore[return-value]

    @property
    def yaw_deg(self) -> float:
        """The pose's rotation about z (the query's heading in the keyframe's frame), degrees: minus the
        hits' ``yaw_deg`` convention."""
        return float(np.degrees(np.arctan2(self.pose[1, 0], self.pose[0, 0])))


@dataclass(frozen=True)
class Match:
    """One hit. ``similarity`` is the descriptor's Eq. 11 value; ``score`` is what it was ranked by (the
    fused re-scoring score, or the similarity in the descriptor's order); ``yaw_deg``/``yaw_score`` the
    relative yaw and its alignment peak (NaN when not computed); ``verification`` the geometric check of
    the best few hits (None for the others, or with verification off)."""

    keyframe_id: int
    similarity: float
    score: float
    yaw_deg: float
    yaw_score: float
    bev_score: float | None = None
    bev_offset_m: tuple[float, float] | None = None
    bev_yaw_deg: float | None = None
    verification: Verification | None = None


@dataclass
class Recognition:
    """The answer: hits best first, which order they are in (``range_alignment`` or ``descriptor``), the
    best ranking score before placement (a confidence for precision-recall), and stage times (ms)."""

    matches: list[Match]
    ranking: str
    confidence: float
    stages_ms: dict[str, float] = field(default_factory=dict)
