"""Geometric verification of the best hits: the query's scan registered to each keyframe's scan.

For the first ``verify_top`` hits (after re-scoring and placement) the query's cloud is registered to the
keyframe's cloud by GICP (``small_gicp``, a maintained registration library), started from the pose the
re-scoring estimated: the hit's yaw (``Match.yaw_deg``) and the BEV offset (``Match.bev_offset_m``; zero in
the descriptor's order, which has none). Two passes, coarse then fine: the coarse one (1 m voxels, 3 m
correspondences) pulls in the BEV's 2 m-cell offsets, the fine one (``verify_voxel_m``,
``verify_correspondence_m``) settles the pose and gives the Hessian.

Both clouds are the stored range images unprojected (``model.range_image.unproject``): the store keeps
every keyframe's range image already (uint16 centimetres), so verification needs no new column and works on
existing maps. The pixel-centre quantisation (0.4 deg columns, 0.44 deg rows for the HDL-64E geometry) moves
points by up to 0.14 m at 40 m; the registration averages thousands of such errors: 0.007 m and 0.04 deg
median error against 0.002 m and 0.008 deg on the raw scans (docs/evaluation.md, "Loop closures").

Per hit it gives (``model.recognition.interfaces.Verification``): the 6-DoF pose of the query's sensor in
the keyframe's sensor frame, the registration's Gauss-Newton Hessian as an information matrix, the RMSE of
the inlier correspondences, and the verified overlap: the share of the query's raised points (0.5 m above
its ground, ``model.bev.raised_mask``) that have a keyframe point within ``verify_inlier_m`` after
registration. Only raised points count because flat ground lines up under any planar pose (model/verify.py
measured Over() of whole images at 0.33-0.55 for frames 150 m apart). The hit is ``accepted`` when the
registration converged, the query has at least ``verify_min_points`` raised points, the registered planar
offset is at most ``accept_max_offset_m`` (a loop closure is a revisit: a frame 15 m down the same street
registers correctly and shares much of its raised structure), and the verified overlap reaches
``accept_min_overlap`` (calibrated on validation worlds: model/evaluation/calibration.py).
"""

from __future__ import annotations

import dataclasses
import time
from functools import lru_cache
from typing import TYPE_CHECKING

import numpy as np

from model.bev import GROUND_PERCENTILE, GROUND_RADIUS_M, RAISED_M
from model.recognition.interfaces import KeyframeSource, Match, Verification

if TYPE_CHECKING:
    from model.range_image import LidarSpec
    from model.recognition.config import RecognizerConfig

# GICP's neighbours for each point's covariance (small_gicp's default).
COVARIANCE_NEIGHBOURS: int = 10


@lru_cache(maxsize=8)
def _directions(spec: LidarSpec) -> np.ndarray:
    """``[H * W, 3]`` unit ray of every pixel (its centre, as ``model.range_image.unproject``)."""
    pitch = np.radians(spec.beam_elevations_deg())[:, None]
    yaw = spec.column_azimuths_rad()[None, :]
    rays = np.stack(np.broadcast_arrays(np.cos(pitch) * np.cos(yaw), np.cos(pitch) * np.sin(yaw),
                                        np.sin(pitch)), axis=-1)
    return rays.reshape(-1, 3)


def scan_cloud(image: np.ndarray, spec: LidarSpec) -> np.ndarray:
    """The range image's valid pixels unprojected: ``[M, 3]`` float64 points in the sensor frame, at the
    pixel centres (``model.range_image.unproject``)."""
    image = np.asarray(image, dtype=np.float32)
    if image.shape != spec.shape:
        raise ValueError(f"range image shape {image.shape} does not match the spec {spec.shape}")
    flat = image.reshape(-1)
    valid = flat > 0
    return flat[valid, None].astype(np.float64) * _directions(spec)[valid]


def raised_height(xyz: np.ndarray, raised_m: float = RAISED_M) -> float:
    """The height above which a point counts as raised: the ground level of ``model.bev.raised_mask`` (the
    10th percentile of the heights within 20 m) plus ``raised_m``; +inf for an empty scan."""
    if len(xyz) == 0:
        return float("inf")
    near = (xyz[:, 0] ** 2 + xyz[:, 1] ** 2) < GROUND_RADIUS_M ** 2
    heights = xyz[near, 2] if near.any() else xyz[:, 2]
    rank = int(GROUND_PERCENTILE / 100.0 * (len(heights) - 1))
    return float(np.partition(heights, rank)[rank] + raised_m)


def initial_guess(match: Match) -> np.ndarray:
    """``[4, 4]`` keyframe_T_query from the re-scoring: turned by ``-yaw_deg`` about z (the hits' yaw is
    the keyframe's heading less the query's), moved by the BEV offset; identity where the yaw is NaN."""
    guess = np.eye(4)
    yaw = np.radians(-match.yaw_deg) if np.isfinite(match.yaw_deg) else 0.0
    guess[0, 0], guess[0, 1], guess[1, 0], guess[1, 1] = np.cos(yaw), -np.sin(yaw), np.sin(yaw), np.cos(yaw)
    if match.bev_offset_m is not None:
        guess[:2, 3] = match.bev_offset_m
    return guess


def information_of(hessian: np.ndarray) -> np.ndarray:
    """small_gicp's Hessian (tangent order rx, ry, rz, tx, ty, tz) as a symmetric information matrix in the
    order tx, ty, tz, rx, ry, rz (g2o's EDGE_SE3 order: translation, then rotation)."""
    h = np.asarray(hessian, dtype=np.float64)
    order = [3, 4, 5, 0, 1, 2]
    h = h[np.ix_(order, order)]
    return 0.5 * (h + h.T)


class _Prepared:
    """One scan's clouds for GICP: fine and coarse voxel-downsampled (covariances, k-d trees), and the fine
    cloud's raised points (for the verified overlap)."""

    def __init__(self, xyz: np.ndarray, config: RecognizerConfig) -> None:
        import small_gicp

        self.fine, self.fine_tree = small_gicp.preprocess_points(
            xyz, downsampling_resolution=config.verify_voxel_m, num_neighbors=COVARIANCE_NEIGHBOURS)
        fine = self.fine.points()[:, :3]
        self.coarse, self.coarse_tree = small_gicp.preprocess_points(
            fine, downsampling_resolution=config.verify_coarse_voxel_m, num_neighbors=COVARIANCE_NEIGHBOURS)
        self.raised = fine[fine[:, 2] > raised_height(xyz)]


class Verifier:
    """Registers the query to the first ``verify_top`` hits' keyframes and decides ``accepted``."""

    def __init__(self, config: RecognizerConfig) -> None:
        self.config = config

    def register(self, query: _Prepared, keyframe: _Prepared, guess: np.ndarray) -> Verification:
        """GICP of ``query`` onto ``keyframe`` from ``guess`` (keyframe_T_query), coarse then fine."""
        import small_gicp

        cfg = self.config
        coarse = small_gicp.align(keyframe.coarse, query.coarse, keyframe.coarse_tree,
                                  init_T_target_source=guess, registration_type="GICP",
                                  max_correspondence_distance=cfg.verify_coarse_correspondence_m,
                                  max_iterations=cfg.verify_max_iterations)
        fine = small_gicp.align(keyframe.fine, query.fine, keyframe.fine_tree,
                                init_T_target_source=coarse.T_target_source, registration_type="GICP",
                                max_correspondence_distance=cfg.verify_correspondence_m,
                                max_iterations=cfg.verify_max_iterations)
        pose = np.asarray(fine.T_target_source, dtype=np.float64)
        raised = query.raised
        overlap, rmse, inliers = 0.0, float("nan"), 0
        if len(raised):
            moved = raised @ pose[:3, :3].T + pose[:3, 3]
            _, sq = keyframe.fine_tree.batch_nearest_neighbor_search(moved)
            dist = np.sqrt(np.asarray(sq, dtype=np.float64))
            inside = dist <= cfg.verify_inlier_m
            inliers = int(inside.sum())
            overlap = inliers / len(raised)
            if inliers:
                rmse = float(np.sqrt(np.mean(dist[inside] ** 2)))
        converged = bool(coarse.converged and fine.converged)
        near = float(np.hypot(pose[0, 3], pose[1, 3])) <= cfg.accept_max_offset_m
        score = float(overlap) if converged and near and len(raised) >= cfg.verify_min_points else 0.0
        accepted = score > 0 and score >= cfg.accept_min_overlap
        return Verification(pose=pose, information=information_of(fine.H), fitness_rmse_m=rmse,
                            overlap=float(overlap), inliers=inliers, points=int(len(raised)),
                            converged=converged, accept_score=score, accepted=bool(accepted))

    def __call__(self, image: np.ndarray, spec: LidarSpec, matches: list[Match], source: KeyframeSource,
                 stages_ms: dict[str, float] | None = None) -> list[Match]:
        """``matches`` with ``verification`` set on the first ``verify_top`` of them whose keyframe has a
        stored range image of the query's shape (the others stay unverified). A source with an attribute
        ``verification_clouds`` (a mapping with ``get`` and item assignment, keyed by (config, keyframe
        id)) keeps each keyframe's prepared clouds there: the offline evaluation's ``MemorySource`` (a dict:
        its frames never change) and the service's store (a bounded LRU per map,
        service/verification_cache.py, that forgets a keyframe when it is deleted)."""
        top = matches[:self.config.verify_top]
        if not top:
            return matches
        start = time.perf_counter()
        cache = getattr(source, "verification_clouds", None)
        held = {m.keyframe_id: cache.get((self.config, m.keyframe_id)) if cache is not None else None
                for m in top}
        wanted = [kid for kid, prepared in held.items() if prepared is None]
        images = source.range_images(wanted) if wanted else {}
        query = _Prepared(scan_cloud(image, spec), self.config)
        out = list(matches)
        for i, match in enumerate(top):
            keyframe = held[match.keyframe_id]
            if keyframe is None:
                stored = images.get(match.keyframe_id)
                if stored is None or stored.shape != image.shape:
                    continue
                keyframe = held[match.keyframe_id] = _Prepared(scan_cloud(stored, spec), self.config)
                if cache is not None:
                    cache[self.config, match.keyframe_id] = keyframe
            out[i] = dataclasses.replace(match, verification=self.register(query, keyframe,
                                                                           initial_guess(match)))
        if stages_ms is not None:
            stages_ms["verify"] = stages_ms.get("verify", 0.0) + (time.perf_counter() - start) * 1000.0
        return out
