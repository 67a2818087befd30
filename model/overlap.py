"""Ground-truth overlap between two LiDAR scans, Over() of Eq. (10), and cached overlap tables.

Over(R_q, R_r) reprojects the reference range image into the query sensor frame (using the relative pose
``T = pose_q^-1 @ pose_r``, poses being LiDAR-to-world 4x4 matrices), then counts the pixels where both the
query image and the reprojected image are valid and their ranges differ by at most ``delta`` metres,
divided by ``min(valid(R_q), valid(R'_r))``.

Two implementations share the convention:

* :func:`overlap` is the scalar reference; it uses :func:`model.range_image.unproject` and
  :func:`model.range_image.project` directly (numpy) and is what the tests pin down.
* :class:`OverlapComputer` computes many pairs at once with torch (a scatter-min replaces the per-pixel
  "closest point wins" of ``project``); it groups pairs by reference frame so each reference is unprojected
  once. Tests check it against :func:`overlap`.

Pairs whose sensor origins are farther apart than ``2 * max_range + delta`` cannot share a pixel (every
point lies within ``max_range`` of its own sensor), so their overlap is exactly 0 and is never computed.
"""

from __future__ import annotations

import hashlib
import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from model.files import writer_tmp
from model.range_image import INVALID_RANGE, LidarSpec, project, unproject

if TYPE_CHECKING:
    import torch

DEFAULT_DELTA: float = 1.0
"""Range tolerance of Eq. (10), metres (the paper and OverlapTransformer use 1 m)."""

DEFAULT_CHUNK_POINTS: int = 4_000_000
"""Upper bound on transformed points held at once by the batched computer (memory ~ 40 bytes each)."""

TABLE_FORMAT_VERSION: int = 1


def relative_pose(pose_q: np.ndarray, pose_r: np.ndarray) -> np.ndarray:
    """The transform that maps points from the reference sensor frame to the query sensor frame."""
    pose_q = np.asarray(pose_q, dtype=np.float64)
    pose_r = np.asarray(pose_r, dtype=np.float64)
    if pose_q.shape != (4, 4) or pose_r.shape != (4, 4):
        raise ValueError(f"poses must be 4x4, got {pose_q.shape} and {pose_r.shape}")
    return np.linalg.solve(pose_q, pose_r)


def max_overlap_distance(spec: LidarSpec, delta: float = DEFAULT_DELTA) -> float:
    """Beyond this distance between sensor origins, Over() is exactly 0 (see the module docstring)."""
    return 2.0 * spec.max_range + delta


def reproject(range_r: np.ndarray, transform: np.ndarray, spec: LidarSpec) -> np.ndarray:
    """Range image of the reference scan seen from another sensor pose.

    Args:
        range_r: (h, w) reference range image, metres, ``INVALID_RANGE`` where empty.
        transform: 4x4 matrix mapping reference-frame points into the target frame.
    Returns:
        (h, w) float32 range image R'_r in the target frame.
    """
    xyz, _ = unproject(np.asarray(range_r, dtype=np.float32), spec)
    transform = np.asarray(transform, dtype=np.float64)
    moved = xyz @ transform[:3, :3].T + transform[:3, 3]
    return project(moved, spec).range


def overlap_of_images(range_q: np.ndarray, reprojected_r: np.ndarray, delta: float = DEFAULT_DELTA) -> float:
    """Eq. (10) for a query image and an already reprojected reference image (same frame)."""
    range_q = np.asarray(range_q, dtype=np.float32)
    reprojected_r = np.asarray(reprojected_r, dtype=np.float32)
    if range_q.shape != reprojected_r.shape:
        raise ValueError(f"image shapes differ: {range_q.shape} vs {reprojected_r.shape}")
    valid_q = range_q > 0
    valid_r = reprojected_r > 0
    denominator = min(int(valid_q.sum()), int(valid_r.sum()))
    if denominator == 0:
        return 0.0
    hits = valid_q & valid_r & (np.abs(range_q - reprojected_r) <= delta)
    return float(hits.sum()) / denominator


def overlap(range_q: np.ndarray, range_r: np.ndarray, pose_q: np.ndarray, pose_r: np.ndarray,
            spec: LidarSpec, delta: float = DEFAULT_DELTA) -> float:
    """Over(R_q, R_r) of Eq. (10): the reference scan reprojected into the query frame.

    Args:
        range_q, range_r: (h, w) range images in metres with ``INVALID_RANGE`` (-1) for empty pixels.
        pose_q, pose_r: 4x4 LiDAR-to-world poses of the two scans.
        spec: the sensor geometry both images were made with.
        delta: range tolerance in metres.
    Returns:
        overlap in [0, 1]; 0 when either image has no valid pixel.
    """
    if np.asarray(range_q).shape != spec.shape:
        raise ValueError(f"query image shape {np.asarray(range_q).shape} does not match {spec.shape}")
    reprojected = reproject(range_r, relative_pose(pose_q, pose_r), spec)
    return overlap_of_images(range_q, reprojected, delta)


class OverlapComputer:
    """Batched Over() for many (query, reference) pairs of one sequence, with torch.

    Args:
        spec: sensor geometry of the range images.
        delta: range tolerance, metres.
        device: torch device ("cpu", "cuda").
        chunk_points: bound on points transformed at once (memory).
    """

    def __init__(self, spec: LidarSpec, delta: float = DEFAULT_DELTA, device: str = "cpu",
                 chunk_points: int = DEFAULT_CHUNK_POINTS) -> None:
        import torch

        self.spec = spec
        self.delta = float(delta)
        self.device = torch.device(device)
        self.chunk_points = int(chunk_points)

    def _reproject_batch(self, points: torch.Tensor, transforms: torch.Tensor) -> torch.Tensor:
        """Reproject one reference cloud (M,3) with B transforms (B,4,4) -> (B, h*w) ranges, inf = empty."""
        import torch

        spec = self.spec
        h, w = spec.shape
        batch = transforms.shape[0]
        moved = torch.einsum("bij,mj->bim", transforms[:, :3, :3], points) + transforms[:, :3, 3:]
        x, y, z = moved.unbind(1)
        r = torch.sqrt(x * x + y * y + z * z)
        u = torch.atan2(y, x).mul_(-0.5 * w / math.pi).add_(0.5 * w).floor_()
        u = torch.remainder(u, w)  # float rounding near azimuth +-pi can land on column -1 or w
        pitch = torch.asin(torch.clamp(z / torch.clamp(r, min=1e-12), -1.0, 1.0))
        fov = math.radians(spec.fov_deg)
        v = pitch.add_(math.radians(spec.fov_down_deg)).mul_(-h / fov).add_(h).floor_()
        keep = (r >= spec.min_range) & (r <= spec.max_range) & (r > 0) & (v >= 0) & (v < h)
        offsets = torch.arange(batch, device=points.device, dtype=points.dtype)[:, None] * (h * w)
        # Dropped points go to one extra slot past the end instead of a costly boolean compaction.
        flat = torch.where(keep, offsets + v * w + u, float(batch * h * w)).long()
        out = torch.full((batch * h * w + 1,), math.inf, dtype=points.dtype, device=points.device)
        out.scatter_reduce_(0, flat.view(-1), r.view(-1), reduce="amin", include_self=True)
        return out[:-1].view(batch, h * w)

    def pairs(self, ranges: np.ndarray, poses: np.ndarray, pairs: np.ndarray,
              progress: bool = False) -> np.ndarray:
        """Over(R_q, R_r) for each row (q, r) of ``pairs``.

        Args:
            ranges: (N, h, w) range images of the sequence (float16/float32, memory-mapped is fine).
            poses: (N, 4, 4) LiDAR-to-world poses.
            pairs: (P, 2) int indices (query, reference).
            progress: show a tqdm bar over reference frames.
        Returns:
            (P,) float32 overlaps.
        """
        import torch
        from tqdm import tqdm

        pairs = np.asarray(pairs, dtype=np.int64).reshape(-1, 2)
        poses = np.asarray(poses, dtype=np.float64)
        if ranges.shape[1:] != self.spec.shape:
            raise ValueError(f"range images {ranges.shape[1:]} do not match the spec {self.spec.shape}")
        if len(poses) != len(ranges):
            raise ValueError(f"{len(poses)} poses for {len(ranges)} range images")
        if len(pairs) and (pairs.min() < 0 or pairs.max() >= len(ranges)):
            raise ValueError("pair index out of range")
        result = np.zeros(len(pairs), dtype=np.float32)
        if len(pairs) == 0:
            return result
        order = np.argsort(pairs[:, 1], kind="stable")
        refs, starts = np.unique(pairs[order, 1], return_index=True)
        bounds = list(starts[1:]) + [len(order)]
        hw = self.spec.beams * self.spec.width
        for ref, lo, hi in tqdm(list(zip(refs, starts, bounds, strict=True)), desc="overlap", unit="ref",
                                disable=not progress):
            xyz, _ = unproject(np.asarray(ranges[ref], dtype=np.float32), self.spec)
            rows = order[lo:hi]
            if len(xyz) == 0:
                continue
            points = torch.from_numpy(xyz.astype(np.float32)).to(self.device)
            step = max(1, self.chunk_points // len(xyz))
            for c in range(0, len(rows), step):
                chunk = rows[c:c + step]
                queries = pairs[chunk, 0]
                rel = np.linalg.solve(poses[queries], np.broadcast_to(poses[ref], (len(queries), 4, 4)))
                rel_t = torch.from_numpy(rel.astype(np.float32)).to(self.device)
                reproj = self._reproject_batch(points, rel_t)
                rq = torch.from_numpy(np.asarray(ranges[queries], dtype=np.float32).reshape(len(queries), hw))
                rq = rq.to(self.device)
                valid_q = rq > 0
                valid_r = torch.isfinite(reproj)
                hits = (valid_q & valid_r & ((rq - reproj).abs() <= self.delta)).sum(1)
                denominator = torch.minimum(valid_q.sum(1), valid_r.sum(1))
                value = torch.where(denominator > 0, hits.double() / denominator.clamp(min=1).double(),
                                    torch.zeros_like(hits, dtype=torch.float64))
                result[chunk] = value.cpu().numpy().astype(np.float32)
        return result

    def under_transforms(self, range_q: np.ndarray, ranges_r: np.ndarray,
                         transforms: np.ndarray) -> np.ndarray:
        """Over(R_r, R'_q) for each reference image of ``ranges_r`` (N, h, w), the query's image ``range_q``
        (h, w) reprojected into that reference's frame by ``transforms[k]`` (N, 4, 4: query frame to
        reference frame). Eq. (10) with the pose given instead of read off two LiDAR-to-world poses: with
        ``transforms[k] = relative_pose(pose_r, pose_q)`` it is :func:`overlap` with the two scans' roles
        swapped (tests/test_overlap.py). Used to verify a candidate under the relative pose a registration
        estimated (model/verify.py)."""
        import torch

        ranges_r = np.asarray(ranges_r, dtype=np.float32)
        transforms = np.asarray(transforms, dtype=np.float64)
        if np.asarray(range_q).shape != self.spec.shape or ranges_r.shape[1:] != self.spec.shape:
            raise ValueError(f"range images {np.asarray(range_q).shape} / {ranges_r.shape[1:]} do not match "
                             f"the spec {self.spec.shape}")
        if transforms.shape != (len(ranges_r), 4, 4):
            raise ValueError(f"expected {len(ranges_r)} transforms 4x4, got {transforms.shape}")
        result = np.zeros(len(ranges_r), dtype=np.float32)
        xyz, _ = unproject(np.asarray(range_q, dtype=np.float32), self.spec)
        if len(xyz) == 0 or len(ranges_r) == 0:
            return result
        points = torch.from_numpy(xyz.astype(np.float32)).to(self.device)
        hw = self.spec.beams * self.spec.width
        valid_r_counts = torch.from_numpy((ranges_r.reshape(len(ranges_r), hw) > 0).sum(1)).to(self.device)
        step = max(1, self.chunk_points // len(xyz))
        for lo in range(0, len(ranges_r), step):
            hi = min(len(ranges_r), lo + step)
            moved = self._reproject_batch(points, torch.from_numpy(transforms[lo:hi].astype(np.float32)))
            rr = torch.from_numpy(ranges_r[lo:hi].reshape(hi - lo, hw)).to(self.device)
            # Only the pixels the moved query fills can overlap: compare there (a few thousand per image)
            # instead of over every pixel; the counts are those of the dense comparison exactly.
            image, pixel = torch.nonzero(torch.isfinite(moved), as_tuple=True)
            reference = rr[image, pixel]
            agree = (reference > 0) & ((reference - moved[image, pixel]).abs() <= self.delta)
            hits = torch.bincount(image[agree], minlength=hi - lo)
            valid_q = torch.bincount(image, minlength=hi - lo)
            denominator = torch.minimum(valid_r_counts[lo:hi], valid_q)
            value = torch.where(denominator > 0, hits.double() / denominator.clamp(min=1).double(),
                                torch.zeros_like(hits, dtype=torch.float64))
            result[lo:hi] = value.cpu().numpy().astype(np.float32)
        return result


def window_pairs(poses: np.ndarray, spec: LidarSpec, delta: float = DEFAULT_DELTA,
                 exclusion: int = 0, max_distance: float | None = None) -> np.ndarray:
    """All ordered pairs (q, r) with r < q - exclusion whose origins are close enough to overlap.

    Args:
        poses: (N, 4, 4) poses.
        exclusion: reference frames must be more than this many frames before the query.
        max_distance: distance cut, metres; default (None) is the exact bound :func:`max_overlap_distance`.
    Returns:
        (P, 2) int64 pairs (query, reference), query-major.
    """
    from scipy.spatial import cKDTree

    poses = np.asarray(poses, dtype=np.float64)
    limit = max_overlap_distance(spec, delta) if max_distance is None else float(max_distance)
    centres = poses[:, :3, 3]
    tree = cKDTree(centres)
    found = tree.query_pairs(limit, output_type="ndarray")
    if len(found) == 0:
        return np.zeros((0, 2), dtype=np.int64)
    q = found.max(axis=1)
    r = found.min(axis=1)
    keep = r < q - exclusion
    result = np.stack([q[keep], r[keep]], axis=1).astype(np.int64)
    return result[np.lexsort((result[:, 1], result[:, 0]))]


@dataclass(frozen=True)
class OverlapTable:
    """Sparse overlaps of one sequence: ``values[k] = Over(R[pairs[k,0]], R[pairs[k,1]])``.

    Pairs that are not listed have overlap 0 when they lie beyond :func:`max_overlap_distance`.
    """

    pairs: np.ndarray
    values: np.ndarray
    num_frames: int

    def dense(self, symmetric: bool = False) -> np.ndarray:
        """(N, N) float32 matrix [query, reference]; with ``symmetric`` the transpose is filled too."""
        mat = np.zeros((self.num_frames, self.num_frames), dtype=np.float32)
        mat[self.pairs[:, 0], self.pairs[:, 1]] = self.values
        if symmetric:
            mat[self.pairs[:, 1], self.pairs[:, 0]] = self.values
        np.fill_diagonal(mat, 1.0)
        return mat


def _table_key(ranges: np.ndarray, poses: np.ndarray, pairs: np.ndarray, spec: LidarSpec,
               delta: float) -> str:
    digest = hashlib.sha256()
    digest.update(json.dumps({"spec": spec.to_dict(), "delta": delta, "v": TABLE_FORMAT_VERSION},
                             sort_keys=True).encode())
    digest.update(np.ascontiguousarray(poses, dtype=np.float64).tobytes())
    digest.update(np.ascontiguousarray(pairs, dtype=np.int64).tobytes())
    # A strided sample of the images: cheap, and changes whenever the scans are regenerated.
    sample = np.asarray(ranges[:: max(1, len(ranges) // 16)], dtype=np.float32)
    digest.update(sample.tobytes())
    return digest.hexdigest()[:20]


def cached_overlap_table(ranges: np.ndarray, poses: np.ndarray, pairs: np.ndarray, spec: LidarSpec,
                         cache_dir: Path | None, delta: float = DEFAULT_DELTA, device: str = "cpu",
                         progress: bool = True) -> OverlapTable:
    """Compute (or load from ``cache_dir``) the overlaps of ``pairs``; the cache key covers every input."""
    pairs = np.asarray(pairs, dtype=np.int64).reshape(-1, 2)
    path = None
    if cache_dir is not None:
        path = Path(cache_dir) / f"overlap_{_table_key(ranges, poses, pairs, spec, delta)}.npz"
        if path.exists():
            with np.load(path) as data:
                return OverlapTable(data["pairs"], data["values"], int(data["num_frames"]))
    values = OverlapComputer(spec, delta, device=device).pairs(ranges, poses, pairs, progress=progress)
    table = OverlapTable(pairs, values, len(ranges))
    if path is not None:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = writer_tmp(path)
        np.savez(tmp, pairs=pairs, values=values, num_frames=np.int64(len(ranges)))
        tmp.replace(path)
    return table


def empty_like_image(spec: LidarSpec) -> np.ndarray:
    """An all-invalid range image of the spec's shape (handy for tests and padding)."""
    return np.full(spec.shape, INVALID_RANGE, dtype=np.float32)
