"""MapClosures (Gupta et al., ICRA 2024; PRBonn's PyPI package ``map-closures``) on short local maps.

MapClosures does not compare single scans: it takes a *local map* (points in the map's frame), aligns it to
the ground, renders a bird's-eye-view density image (0.5 m cells), extracts ORB features, matches them
against every earlier map in a Hamming binary search tree and, for each earlier map with enough matches,
fits a 2-D rigid transform with RANSAC; the score of a (query, reference) pair is its number of inliers.
Each call both queries and adds the map to the package's database.

How the evaluation feeds it (``LocalMapBuilder``): frame ``i``'s local map is the points of frames
``i - window + 1 .. i`` (each scan back-projected from its range image, exactly the points Scan Context and
M2DP get), moved into frame ``i``'s sensor frame with the ground-truth poses (``pose_i^-1 @ pose_j``) and
voxelised with the package's own ``VoxelMap`` at the density-image resolution (as the package's pipeline
does with its odometry local maps). Maps are given to the package in frame order, one per frame, with id =
frame index, so every frame is one database entry and query ``i`` can only match frames ``< i``; frames
inside the evaluation's exclusion window are never scored (the scorer scores the protocol's database only).
The query's own local map uses its ``window - 1`` predecessors as input, like the odometry local map the
method is designed for; ``window`` must not exceed the exclusion window.

Ranking (``closures``): the package can return every validated candidate of a query with its inlier count
(``get_closures``), not a score for every database frame. Database frames are ranked by inliers; frames
that are not candidates (no ORB matches, or too few to validate) all rank after every candidate in a fixed
random order. So Recall@1 and the precision-recall curve (top-1 inliers as the confidence) are the
method's own; Recall@N for larger N is partly that random fallback.
"""

from __future__ import annotations

import numpy as np

from model.range_image import LidarSpec, unproject

WINDOW: int = 5
"""Frames per local map (the frame and its 4 predecessors: about 4.6 m of driving at ~0.92 m per frame)."""

INSTALL_HINT = "pip install map-closures  (or: pip install -e '.[baselines]')"


def load_package():
    try:
        from map_closures.config import MapClosuresConfig
        from map_closures.map_closures import MapClosures
        from map_closures.voxel_map import VoxelMap
    except ImportError as exc:
        raise ImportError(f"the MapClosures baseline needs the package map-closures: {INSTALL_HINT}") from exc
    return MapClosures, MapClosuresConfig, VoxelMap


def window_transforms(poses: np.ndarray, i: int, window: int) -> list[tuple[int, np.ndarray]]:
    """The frames of frame ``i``'s local map and the transforms of their points into frame ``i``.

    Frames ``max(0, i - window + 1) .. i`` (never a later one), each with ``pose_i^-1 @ pose_j``
    (poses are sensor-to-world 4 x 4).
    """
    if window < 1:
        raise ValueError(f"window must be >= 1, got {window}")
    poses = np.asarray(poses, dtype=np.float64)
    inv = np.linalg.inv(poses[i])
    return [(j, inv @ poses[j]) for j in range(max(0, i - window + 1), i + 1)]


def transform_points(points: np.ndarray, transform: np.ndarray) -> np.ndarray:
    return np.asarray(points, dtype=np.float64) @ transform[:3, :3].T + transform[:3, 3]


class LocalMapBuilder:
    """Frame-``i`` local maps from range images and ground-truth poses (see the module docstring).

    Each scan is voxelised once (``voxel_size``, points kept within ``max_range``); a local map re-voxelises
    the ``window`` scans moved into frame ``i``. ``voxel_size=None`` skips voxelising (plain numpy; tests).
    """

    def __init__(self, ranges: np.ndarray, poses: np.ndarray, spec: LidarSpec, window: int = WINDOW,
                 voxel_size: float | None = 0.5) -> None:
        if window < 1:
            raise ValueError(f"window must be >= 1, got {window}")
        self.ranges = ranges
        self.poses = np.asarray(poses, dtype=np.float64)
        self.spec = spec
        self.window = window
        self.voxel_size = voxel_size
        self._scans: dict[int, np.ndarray] = {}
        self._voxel_map = None if voxel_size is None else load_package()[2]

    def _voxelise(self, parts: list[tuple[np.ndarray, np.ndarray]]) -> np.ndarray:
        if self._voxel_map is None:
            return np.concatenate([transform_points(p, t) for p, t in parts]) if parts else np.zeros((0, 3))
        vm = self._voxel_map(self.voxel_size, float(self.spec.max_range))
        for points, transform in parts:
            vm.integrate_frame(np.ascontiguousarray(points, dtype=np.float64), transform)
        return vm.point_cloud()

    def scan(self, j: int) -> np.ndarray:
        """Frame ``j``'s points in its own sensor frame (voxelised once, kept while a window needs them)."""
        if j not in self._scans:
            xyz, _ = unproject(np.asarray(self.ranges[j], dtype=np.float32), self.spec)
            self._scans[j] = xyz if self._voxel_map is None else self._voxelise([(xyz, np.eye(4))])
        return self._scans[j]

    def local_map(self, i: int) -> np.ndarray:
        """Points of frames ``i - window + 1 .. i`` in frame ``i``'s sensor frame."""
        parts = [(self.scan(j), transform) for j, transform in window_transforms(self.poses, i, self.window)]
        for old in [k for k in self._scans if k <= i - self.window]:
            del self._scans[old]  # frames are visited in order; older scans are not needed again
        return self._voxelise(parts)


class MapClosuresDatabase:
    """The package's matcher: ``add_and_match(i, local_map)`` adds map ``i`` and returns its candidates.

    Args: the package's ``MapClosuresConfig`` fields (defaults: 0.5 m density cells, density threshold
    0.05, Hamming threshold 50, 5 inliers for its own accept decision, which is not used for ranking).
    """

    def __init__(self, **config: float) -> None:
        MapClosures, MapClosuresConfig, _ = load_package()
        self.config = MapClosuresConfig(**config)
        self.matcher = MapClosures(self.config)
        self.last_id = -1

    def add_and_match(self, frame_id: int, local_map: np.ndarray) -> dict[int, tuple[int, np.ndarray]]:
        """Candidates ``{reference id: (inliers, 4x4 pose reference map -> query map)}`` among earlier ids."""
        if frame_id <= self.last_id:
            raise ValueError(f"maps must be added in increasing id order ({frame_id} after {self.last_id})")
        self.last_id = frame_id
        closures = self.matcher.get_closures(int(frame_id), np.ascontiguousarray(local_map, dtype=np.float64))
        out: dict[int, tuple[int, np.ndarray]] = {}
        for c in closures:
            ref = int(c.source_id)
            if ref < frame_id and int(c.number_of_inliers) > out.get(ref, (-1, None))[0]:
                out[ref] = (int(c.number_of_inliers), np.asarray(c.pose, dtype=np.float64))
        return out


def pose_yaw_deg(pose: np.ndarray) -> float:
    """Yaw (degrees) of a 4 x 4 reference-to-query transform (the convention of ``relative_yaw_deg``)."""
    return float(np.degrees(np.arctan2(pose[1, 0], pose[0, 0])))
