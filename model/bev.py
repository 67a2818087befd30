"""Bird's-eye-view registration of two scans over yaw and translation (beyond the paper).

The range-image alignment of ``model.rerank`` compares what two scans see from one point. It cannot tell
that a scan 20 m before a junction and a scan taken on the junction by a pass across it see the same
buildings: the near facades differ, and a longitudinal move of the viewpoint does not help. From above
the buildings are the same after a rotation and a shift. So each scan becomes a top-down occupancy grid of
its raised points (walls, poles, trees, cars; the ground is left out), and a candidate is scored by the
best normalised cross-correlation of the query's grid with the candidate's over a set of yaw angles (the
query's points rotated) and all shifts up to ``max_shift_m`` (the FFT). The peak
gives the score in [0, 1] and the relative pose (yaw, x, y) that achieves it.

Grids are built from range images (the pixel rays of ``model.range_image.unproject``), so the service,
the eval and real KITTI-layout data share this code.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from functools import lru_cache
from typing import Any

import numpy as np

from model.range_image import LidarSpec

# Cells of CELL_M metres over a square of +-RADIUS_M around the sensor, and shifts up to MAX_SHIFT_M searched
# (the FFT size keeps them free of wrap-around). 2 m cells, as 1 m cells cost 15 times as much (on +-40 m
# with shifts to 30 m, a 64 x 64 FFT). 60 / 40 m were chosen from R in 40 / 60 / 80 and S in 30 / 40 / 50 by
# the mean Recall@1% over val_city seeds 0-2 (0.9558 -> 0.9575; 80 / 40 had 0.9579 but lost to 60 / 40 on
# the deciding seeds 3 and 4) and kept because they won there (0.9582 -> 0.9631, mean Recall@1
# 0.9177 -> 0.9211), measured with a 96 x 96 FFT (the side is 80 here: ``fast_fft_size``).
CELL_M: float = 2.0
RADIUS_M: float = 60.0
MAX_SHIFT_M: float = 40.0
# Yaw angles tried, evenly over the full turn: 72 (5 deg) rather than 36 (10 deg), by a rule fixed in
# advance: with the queries turned by a random yaw Recall@1 rose on val_city seeds 0 and 1
# (0.9192 -> 0.9346, 0.8844 -> 0.9094) and unturned it fell nowhere; one FFT per step, so twice the cost.
YAW_STEPS: int = 72
# A point is raised when it stands RAISED_M above the scan's ground level, taken as the GROUND_PERCENTILE-th
# percentile of the heights of the points within GROUND_RADIUS_M (a spinning LiDAR sees mostly road there).
RAISED_M: float = 0.5
GROUND_PERCENTILE: float = 10.0
GROUND_RADIUS_M: float = 20.0
_TINY: float = 1e-12


# Odd factors of the FFT sides tried (times a power of two). pocketfft (torch.fft) is fast on these; on 1
# thread an inverse 2-D FFT of 100 grids took 1.04 / 1.61 / 2.19 / 3.44 ms at sides 64 / 72 / 80 / 96 and
# 3.16 / 4.03 / 3.35 ms at 75 / 81 / 90 (interleaved, best of 7), so 80 = 5 x 16 is worth having
# and odd parts such as 25, 27 or 45 are not.
FFT_ODD_FACTORS: tuple[int, ...] = (1, 3, 5, 9)


def fast_fft_size(need: int) -> int:
    """The smallest side >= ``need`` of the form 2^a f, f in ``FFT_ODD_FACTORS``. The factors 3 and 9
    give sides between the powers of two (for 60 + 20 cells: 96, not 128), and 5 a closer one still (80, not
    96: the BEV term's FFTs cost 0.64 of 96's)."""
    if need < 1:
        raise ValueError(f"an FFT side must be >= 1, got {need}")
    sizes = [factor * 2 ** max(0, int(np.ceil(np.log2(need / factor)))) for factor in FFT_ODD_FACTORS]
    return min(n for n in sizes if n >= need)


@dataclass(frozen=True)
class BevConfig:
    """Geometry of the grids and of the search."""

    cell_m: float = CELL_M
    radius_m: float = RADIUS_M
    max_shift_m: float = MAX_SHIFT_M
    yaw_steps: int = YAW_STEPS
    raised_m: float = RAISED_M
    # The padded FFT side; None = ``fast_fft_size`` of the side the search needs. Every side that fits gives
    # bit-identical results (whole counts, ``yaw_correlations``; tests/test_bev.py); bench.rerank times them.
    fft_side: int | None = None

    def __post_init__(self) -> None:
        if self.cell_m <= 0 or self.radius_m <= self.cell_m or self.max_shift_m < 0 or self.yaw_steps < 1:
            raise ValueError(f"invalid BEV config {self}")
        if self.fft_side is not None and self.fft_side < self.needed_fft_side:
            raise ValueError(f"an FFT side of {self.fft_side} wraps shifts of {self.max_shift_m} m onto a "
                             f"{self.cells}-cell grid; it must be >= {self.needed_fft_side}")

    @property
    def cells(self) -> int:
        """Grid side, cells."""
        return int(np.ceil(2 * self.radius_m / self.cell_m))

    @property
    def max_shift_cells(self) -> int:
        """The largest whole-cell lag searched along one axis (``searched_shifts``)."""
        return int(np.floor(self.max_shift_m / self.cell_m))

    @property
    def needed_fft_side(self) -> int:
        """The least padded side at which no searched shift wraps content onto content: the circular
        correlation at a lag d with |d| <= ``max_shift_cells`` then holds only the linear one at d, as the
        one at d -+ side would need grids wider than ``cells``. The shift is rounded down, as searched
        (``max_shift_cells``), so a ``max_shift_m`` that is not a whole number of cells asks for no more side
        than the search needs."""
        return self.cells + self.max_shift_cells

    @property
    def fft_size(self) -> int:
        """Padded side of the FFTs: ``fft_side``, or the fastest that fits (``fast_fft_size``)."""
        return self.fft_side if self.fft_side is not None else fast_fft_size(self.needed_fft_side)

    @property
    def yaws_rad(self) -> np.ndarray:
        return np.arange(self.yaw_steps) * (2 * np.pi / self.yaw_steps)


@lru_cache(maxsize=8)
def _directions(spec: LidarSpec) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Unit x, y and z of every pixel's ray, each ``[H, W]`` float32 (the pixel centres of ``unproject``)."""
    pitch = np.radians(spec.beam_elevations_deg())[:, None]
    yaw = spec.column_azimuths_rad()[None, :]
    return tuple(np.ascontiguousarray(np.broadcast_to(a, spec.shape), dtype=np.float32)
                 for a in (np.cos(pitch) * np.cos(yaw), np.cos(pitch) * np.sin(yaw), np.sin(pitch)))


def raised_mask(image: np.ndarray, spec: LidarSpec, raised_m: float = RAISED_M) -> np.ndarray:
    """``[H, W]`` bool: the range image's pixels whose points stand ``raised_m`` above its ground level."""
    image = np.asarray(image, dtype=np.float32)
    if image.shape != spec.shape:
        raise ValueError(f"range image shape {image.shape} does not match the spec {spec.shape}")
    ux, uy, uz = _directions(spec)
    valid = image > 0
    x, y, z = image * ux, image * uy, image * uz
    near = valid & (x * x + y * y < GROUND_RADIUS_M ** 2)
    heights = z[near] if near.any() else z[valid]
    if len(heights) == 0:
        return np.zeros(spec.shape, dtype=bool)
    rank = int(GROUND_PERCENTILE / 100.0 * (len(heights) - 1))
    ground = np.partition(heights, rank)[rank]
    return valid & (z > ground + raised_m)


def raised_points(image: np.ndarray, spec: LidarSpec, raised_m: float = RAISED_M) -> np.ndarray:
    """The ``[M, 2]`` x, y of the range image's points that stand ``raised_m`` above its ground level."""
    image = np.asarray(image, dtype=np.float32)
    raised = raised_mask(image, spec, raised_m)
    ux, uy, _ = _directions(spec)
    return np.stack([(image * ux)[raised], (image * uy)[raised]], axis=1)


def occupancy(xy: np.ndarray, config: BevConfig) -> np.ndarray:
    """``[cells, cells]`` float32 grid, 1 where a point falls (row = x, column = y, origin at the centre)."""
    n = config.cells
    cell = np.floor((np.asarray(xy) + config.radius_m) / config.cell_m)
    row, col = cell[:, 0], cell[:, 1]
    # compared and combined as floats (whole numbers, exact): per column, not np.all over axis 1 (a third of
    # the time); NaN and inf compare False, so they fall outside as before
    inside = (row >= 0) & (row < n) & (col >= 0) & (col < n)
    grid = np.zeros(n * n, dtype=np.float32)
    grid[(row[inside] * n + col[inside]).astype(np.int64)] = 1.0
    return grid.reshape(n, n)


def rotated(xy: np.ndarray, yaw_rad: float) -> np.ndarray:
    """Points ``[M, 2]`` turned by ``yaw_rad`` about z (counter-clockwise seen from above)."""
    c, s = np.cos(yaw_rad), np.sin(yaw_rad)
    return np.asarray(xy) @ np.array([[c, s], [-s, c]])


def _binary(grids: np.ndarray) -> np.ndarray:
    """Grids ``[N, cells, cells]`` as float32, refused (ValueError) unless every cell is 0 or 1
    (``occupancy``): the correlations are then whole counts of shared cells, which ``yaw_correlations``
    rounds to."""
    grids = np.asarray(grids, dtype=np.float32)
    if not np.all((grids == 0) | (grids == 1)):
        raise ValueError("BEV grids must hold 0 or 1 in every cell (model.bev.occupancy)")
    return grids


def _spectra(grids: np.ndarray, config: BevConfig):
    """0/1 grids ``[N, cells, cells]`` -> their padded 2-D real FFTs (torch, complex64)."""
    import torch

    size = config.fft_size
    return torch.fft.rfft2(torch.as_tensor(grids), s=(size, size))


@dataclass(frozen=True)
class BevMatch:
    """Per candidate: the correlation peak in [0, 1], and the yaw (deg) and shift (m, x and y) at which it is
    reached: the candidate's grid looks like the query's points turned by ``yaw_deg`` about z, then moved by
    ``shift_m`` (tests/test_bev.py pins the convention)."""

    score: np.ndarray
    yaw_deg: np.ndarray
    shift_m: np.ndarray  # [N, 2]

    @property
    def relative_yaw_deg(self) -> np.ndarray:
        """``-yaw_deg`` in (-180, 180]: the yaw in the convention of ``model.yaw.estimate_yaw`` and of the
        hits (the query is the candidate turned by this about z)."""
        from model.metrics import wrap_degrees

        return wrap_degrees(-np.asarray(self.yaw_deg, dtype=np.float64))


def _shift_mask(config: BevConfig) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The shifts searched: the rows (x lags) of the padded correlation that hold any of them, their flat
    indices in those rows (row-major, rows in ascending order), and their (dx, dy) in cells."""
    size = config.fft_size
    lags = np.fft.fftfreq(size, 1.0 / size).astype(np.int64)
    dx, dy = np.meshgrid(lags, lags, indexing="ij")
    keep = np.hypot(dx, dy) * config.cell_m <= config.max_shift_m
    rows = np.nonzero(keep.any(axis=1))[0]
    return rows, np.nonzero(keep[rows].reshape(-1))[0], np.stack([dx[keep], dy[keep]], 1)


def searched_shifts(config: BevConfig) -> np.ndarray:
    """``[S, 2]`` (dx, dy) in cells of the shifts within ``max_shift_m``, in the order of the columns of
    ``yaw_correlations``."""
    return _shift_mask(config)[2]


def yaw_correlations(query_xy: np.ndarray, candidate_grids: np.ndarray, config: BevConfig) -> Iterator[Any]:
    """For each of ``config.yaws_rad`` in turn, a torch float64 tensor ``[N, S]``: the normalised
    correlation of the query's raised points ``[M, 2]``, turned by that yaw, with each 0/1 candidate grid
    ``[N, cells, cells]`` (``occupancy``) at every searched shift (``searched_shifts``); one FFT for all
    candidates per yaw.

    Both grids are 0/1, so a correlation is a whole number of shared cells over the two grids' norms (the
    square roots of their occupied cells). The FFT's sum is rounded to that whole number before the division
    (its float error is far below 0.5 cell at these sizes), so equal counts tie exactly and the values do not
    depend on the FFT side or on rounding (unrounded, the ties between shifts that share as many cells would
    fall to float rounding). The inverse 2-D FFT is taken one axis at a time, the second pass (along
    y) only over the rows whose x lag lies within the shift limit (41 of 80 at the defaults)."""
    for shared, norm in _shared_counts(query_xy, candidate_grids, config):
        yield shared.double() / norm[:, None]


def _shared_counts(query_xy: np.ndarray, candidate_grids: np.ndarray, config: BevConfig) -> Iterator[Any]:
    """Per yaw of ``config.yaws_rad``: (the whole counts of shared cells ``[N, S]``, float32, and the norms
    ``[N]``, float64) whose quotient is ``yaw_correlations``' value."""
    import torch

    grids = _binary(candidate_grids)
    count, size = len(grids), config.fft_size
    spectra = _spectra(grids, config)
    rows, flat, _ = _shift_mask(config)
    rows_t, flat_t = torch.as_tensor(rows), torch.as_tensor(flat)
    queries = np.stack([occupancy(rotated(query_xy, yaw), config) for yaw in config.yaws_rad])
    query_spectra = torch.conj(_spectra(queries, config))
    candidate_cells = grids.reshape(count, -1).sum(axis=1, dtype=np.float64)
    query_cells = queries.reshape(len(queries), -1).sum(axis=1, dtype=np.float64)
    for k in range(len(queries)):
        along_x = torch.fft.ifft(query_spectra[k][None] * spectra, dim=-2)[:, rows_t]
        shared = torch.fft.irfft(along_x, n=size, dim=-1).reshape(count, -1)[:, flat_t].round()
        yield shared, torch.as_tensor(np.sqrt(query_cells[k] * candidate_cells)).clamp_min(_TINY)


def register(query_xy: np.ndarray, candidate_grids: np.ndarray, config: BevConfig) -> BevMatch:
    """Best yaw and shift of the query's raised points ``[M, 2]`` onto each candidate grid ``[N, cells,
    cells]`` (``occupancy``): for each of ``config.yaw_steps`` turns of the query, one FFT correlation with
    all candidates at once, searched over the shifts within ``max_shift_m``. Ties keep the first shift in
    ``searched_shifts``' order within a yaw (equal counts tie exactly: ``yaw_correlations``), then the first
    yaw among equal float64 scores."""
    import torch

    candidate_grids = np.asarray(candidate_grids)
    count = len(candidate_grids)
    if count == 0:
        return BevMatch(np.zeros(0), np.zeros(0), np.zeros((0, 2)))
    values = torch.empty(config.yaw_steps, count, dtype=torch.float64)
    peaks = torch.empty(config.yaw_steps, count, dtype=torch.int64)
    for k, (shared, norm) in enumerate(_shared_counts(query_xy, candidate_grids, config)):
        # the norm is one number per candidate and yaw, so the peak of the counts is the peak of the
        # normalised correlation (same first index among ties): divide only the peaks
        best, peaks[k] = shared.max(dim=1)
        values[k] = best.double() / norm
    best_k = values.argmax(dim=0).numpy()
    columns = np.arange(count)
    score = values.numpy()[best_k, columns].astype(np.float64)
    shift = searched_shifts(config)[peaks.numpy()[best_k, columns]] * config.cell_m
    return BevMatch(np.maximum(score, 0.0), np.degrees(config.yaws_rad[best_k]), shift)


def placed_query_xy(candidate_poses: np.ndarray, shift_m: np.ndarray) -> np.ndarray:
    """``[N, 2]`` map x, y of the query's sensor as each candidate's registration places it: the query's
    origin lands at ``shift_m`` in the candidate's frame (``BevMatch``), carried into the map by the
    candidate's pose ``[N, 4, 4]`` (sensor to map; a level sensor is assumed, as for the grids)."""
    poses = np.asarray(candidate_poses, dtype=np.float64)
    shift = np.asarray(shift_m, dtype=np.float64)
    return poses[:, :2, 3] + np.einsum("nij,nj->ni", poses[:, :2, :2], shift)


def placed_query_heading_deg(candidate_poses: np.ndarray, relative_yaw_deg: np.ndarray) -> np.ndarray:
    """``[N]`` map heading (deg, in (-180, 180]) of the query as each candidate's registration turns it: the
    candidate's heading (its pose's x axis seen from above) less the relative yaw
    (``BevMatch.relative_yaw_deg``, the convention of ``model.metrics.relative_yaw_deg``: the candidate's
    heading less the query's)."""
    from model.metrics import wrap_degrees

    poses = np.asarray(candidate_poses, dtype=np.float64)
    heading = np.degrees(np.arctan2(poses[:, 1, 0], poses[:, 0, 0]))
    return wrap_degrees(heading - np.asarray(relative_yaw_deg, dtype=np.float64))


def query_to_candidate(match: BevMatch) -> np.ndarray:
    """``[N, 4, 4]`` transforms that carry the query's points into each candidate's sensor frame as the
    registration estimates it: turned by ``yaw_deg`` about z, then moved by ``shift_m`` (``BevMatch``'s
    convention). Both sensors are taken as level and at the same height above their ground, as the grids
    assume, so the transforms have no tilt and no vertical shift."""
    yaw = np.radians(np.asarray(match.yaw_deg, dtype=np.float64))
    shift = np.asarray(match.shift_m, dtype=np.float64).reshape(-1, 2)
    transforms = np.tile(np.eye(4), (len(yaw), 1, 1))
    transforms[:, 0, 0], transforms[:, 0, 1] = np.cos(yaw), -np.sin(yaw)
    transforms[:, 1, 0], transforms[:, 1, 1] = np.sin(yaw), np.cos(yaw)
    transforms[:, :2, 3] = shift
    return transforms
