"""Exact ray casting of a spinning LiDAR's ray fan against a ``Scene``, vectorised with numpy.

All rays start at the sensor origin, so a primitive can only be hit by the rays inside its angular
footprint as seen from the sensor: an azimuth interval (from its footprint) times an elevation interval
(from its vertical span and nearest/farthest horizontal distance). We enumerate exactly those
(primitive, ray) pairs, intersect each pair analytically, and keep the nearest hit per ray. Together with
the spatial grid (``Scene.near``), which drops primitives beyond the sensor's reach, this is the culling;
no pair whose ray could hit the primitive is ever skipped, so the result is exact.

Frames: everything here works in the sensor frame (x forward, y left, z up, origin at the optical
centre). ``to_sensor_frame`` moves the world's primitives there for a sensor at ``(x, y, z)`` with yaw.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from sim.scene import BOX_FIELDS, CYLINDER_FIELDS, SPHEROID_FIELDS, Ground, Primitives, Scene

NO_HIT: float = math.inf
# At most this many (primitive, ray) pairs are intersected at once, to bound temporary memory.
PAIR_CHUNK: int = 400_000
# Safety margin (in columns) around each azimuth interval, on top of the beams' azimuth offsets.
COLUMN_MARGIN: int = 1
# Azimuth padding per radian of sensor tilt (see _candidate_pairs).
TILT_AZIMUTH_PAD: float = 2.0
# Directions with a component smaller than this are treated as parallel to a slab or plane.
PARALLEL_EPS: float = 1e-12
# Ground with a height raster: Newton steps from the tangent plane, and the largest height error (metres)
# of a converged hit.
GROUND_NEWTON_STEPS: int = 6
GROUND_TOLERANCE: float = 0.02


@dataclass(frozen=True)
class RayPattern:
    """The fan of rays of one revolution: ``beams`` rows times ``columns`` firing azimuths.

    Ray ``b * columns + c`` has elevation ``elevations[b]`` and azimuth ``column_azimuth(c) +
    azimuth_offsets[b]``, with ``column_azimuth(c) = pi * (1 - 2 (c + 0.5) / columns)`` (the range image's
    convention: the column index grows clockwise).
    """

    elevations: np.ndarray
    azimuth_offsets: np.ndarray
    columns: int

    def __post_init__(self) -> None:
        if self.elevations.ndim != 1 or self.elevations.shape != self.azimuth_offsets.shape:
            raise ValueError("elevations and azimuth_offsets must be 1-D arrays of the same length")
        if np.any(np.diff(self.elevations) >= 0):
            raise ValueError("elevations must be strictly decreasing (row 0 is the highest beam)")
        if self.columns < 1:
            raise ValueError(f"columns must be positive, got {self.columns}")

    @property
    def beams(self) -> int:
        return len(self.elevations)

    @property
    def n_rays(self) -> int:
        return self.beams * self.columns

    def azimuths(self) -> np.ndarray:
        """(beams, columns) azimuth of every ray, radians."""
        base = math.pi * (1.0 - 2.0 * (np.arange(self.columns) + 0.5) / self.columns)
        return base[None, :] + self.azimuth_offsets[:, None]

    def directions(self) -> np.ndarray:
        """(n_rays, 3) unit direction of every ray in the sensor frame."""
        az = self.azimuths()
        el = np.broadcast_to(self.elevations[:, None], az.shape)
        ce = np.cos(el)
        return np.stack([ce * np.cos(az), ce * np.sin(az), np.sin(el)], axis=-1).reshape(-1, 3)


@dataclass
class Hits:
    """Nearest hit per ray: ``t`` (n_rays,) range in metres (``NO_HIT`` if none), ``cos_incidence`` in
    [0, 1], ``material`` and ``obj`` (``-1`` static world) of the surface hit (meaningless where no hit)."""

    t: np.ndarray
    cos_incidence: np.ndarray
    material: np.ndarray
    obj: np.ndarray


def to_sensor_frame(scene: Scene, x: float, y: float, z: float, yaw: float) -> tuple[Scene, np.ndarray]:
    """Primitives of ``scene`` expressed in the frame of a sensor at ``(x, y, z)`` with heading ``yaw``.

    Returns the moved scene (its ground is left in world coordinates) and the 2x2 rotation sensor->world.
    """
    c, s = math.cos(yaw), math.sin(yaw)

    def move(prims: Primitives, has_yaw: bool, z_fields: tuple[str, ...]) -> Primitives:
        p = prims.params.copy()
        dx, dy = prims.col("cx") - x, prims.col("cy") - y
        p[:, prims.fields.index("cx")] = c * dx + s * dy
        p[:, prims.fields.index("cy")] = -s * dx + c * dy
        for name in z_fields:
            p[:, prims.fields.index(name)] -= z
        if has_yaw:
            p[:, prims.fields.index("yaw")] -= yaw
        return Primitives(prims.fields, p, prims.material, prims.obj)

    moved = Scene(move(scene.boxes, True, ("z0", "z1")), move(scene.cylinders, False, ("z0", "z1")),
                  move(scene.spheroids, False, ("cz",)), scene.ground)
    return moved, np.array([[c, -s], [s, c]])


def _angular_footprint(prims: Primitives) -> tuple[np.ndarray, ...]:
    """Per primitive (sensor frame): azimuth centre and half width (pi: all around), nearest and farthest
    horizontal distance of its footprint, and its vertical span relative to the sensor."""
    cx, cy = prims.col("cx"), prims.col("cy")
    d = np.hypot(cx, cy)
    az_c = np.arctan2(cy, cx)
    if prims.fields == BOX_FIELDS:
        hx, hy, yaw = prims.col("hx"), prims.col("hy"), prims.col("yaw")
        cyaw, syaw = np.cos(yaw), np.sin(yaw)
        sx = np.array([1, 1, -1, -1])[None, :]
        sy = np.array([1, -1, -1, 1])[None, :]
        px = cx[:, None] + sx * hx[:, None] * cyaw[:, None] - sy * hy[:, None] * syaw[:, None]
        py = cy[:, None] + sx * hx[:, None] * syaw[:, None] + sy * hy[:, None] * cyaw[:, None]
        rel = np.angle(np.exp(1j * (np.arctan2(py, px) - az_c[:, None])))
        lo, hi = rel.min(axis=1), rel.max(axis=1)
        # Nearest footprint point: the origin in the box frame, clamped to the rectangle.
        ox, oy = -(cyaw * cx + syaw * cy), -(-syaw * cx + cyaw * cy)
        qx, qy = np.abs(ox) - hx, np.abs(oy) - hy
        rho_min = np.hypot(np.maximum(qx, 0.0), np.maximum(qy, 0.0))
        rho_max = np.hypot(px, py).max(axis=1)
        inside = (qx <= 0) & (qy <= 0)
        az_mid, half = az_c + 0.5 * (lo + hi), 0.5 * (hi - lo)
        half = np.where(inside, math.pi, half)
        z_lo, z_hi = prims.col("z0"), prims.col("z1")
    else:
        r = prims.col("r")
        inside = d <= r
        with np.errstate(invalid="ignore"):
            half = np.where(inside, math.pi, np.arcsin(np.clip(r / np.maximum(d, 1e-9), 0.0, 1.0)))
        az_mid = az_c
        rho_min, rho_max = np.maximum(d - r, 0.0), d + r
        if prims.fields == CYLINDER_FIELDS:
            z_lo, z_hi = prims.col("z0"), prims.col("z1")
        else:
            z_lo, z_hi = prims.col("cz") - prims.col("rz"), prims.col("cz") + prims.col("rz")
    el_hi = np.arctan2(z_hi, np.where(z_hi > 0, rho_min, rho_max))
    el_lo = np.arctan2(z_lo, np.where(z_lo > 0, rho_max, rho_min))
    return az_mid, half, el_lo, el_hi


def _candidate_pairs(prims: Primitives, pattern: RayPattern,
                     tilt_rad: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """(primitive id, ray id) for every ray inside each primitive's angular footprint.

    ``tilt_rad`` (the rotation angle of the sensor's roll and pitch) bounds how far a ray moves from its
    nominal elevation; in azimuth a ray at elevation e moves by at most ~tilt / cos(e), which the 2 x
    padding covers for |e| < 60 deg (the fan of every preset stays within +-46 deg).
    """
    if len(prims) == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    az_mid, half, el_lo, el_hi = _angular_footprint(prims)
    half = np.where(half >= math.pi, math.pi, np.minimum(half + TILT_AZIMUTH_PAD * tilt_rad, math.pi))
    el_lo, el_hi = el_lo - tilt_rad, el_hi + tilt_rad
    w = pattern.columns
    pad = COLUMN_MARGIN + float(np.abs(pattern.azimuth_offsets).max()) * w / (2 * math.pi)
    # Column position (continuous) of an azimuth a: 0.5 w (1 - a/pi) - 0.5, decreasing in a.
    c_lo = np.floor(0.5 * w * (1.0 - (az_mid + half) / math.pi) - 0.5 - pad).astype(np.int64)
    c_hi = np.ceil(0.5 * w * (1.0 - (az_mid - half) / math.pi) - 0.5 + pad).astype(np.int64)
    n_cols = np.minimum(c_hi - c_lo + 1, w)
    full = half >= math.pi
    c_lo = np.where(full, 0, c_lo)
    n_cols = np.where(full, w, n_cols)
    # Rows: elevations decrease with the row index. Rows whose elevation lies in [el_lo, el_hi].
    el_asc = pattern.elevations[::-1]
    r_first = pattern.beams - np.searchsorted(el_asc, el_hi, side="right")
    r_last = pattern.beams - 1 - np.searchsorted(el_asc, el_lo, side="left")
    n_rows = np.maximum(r_last - r_first + 1, 0)
    counts = n_rows * n_cols
    total = int(counts.sum())
    prim = np.repeat(np.arange(len(prims)), counts)
    start = np.cumsum(counts) - counts
    k = np.arange(total) - np.repeat(start, counts)
    nc = n_cols[prim]
    row = r_first[prim] + k // nc
    col = (c_lo[prim] + k % nc) % w
    return prim, row * w + col


def _hit_boxes(p: np.ndarray, d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Slab test for oriented upright boxes; p (n, 7) per pair, d (n, 3) unit ray directions."""
    cx, cy, z0, z1, hx, hy, yaw = p.T
    c, s = np.cos(yaw), np.sin(yaw)
    # Ray origin (sensor, 0) and direction in the box frame.
    ox, oy = -(c * cx + s * cy), -(-s * cx + c * cy)
    dx, dy = c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]
    dz = d[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        ix = 1.0 / np.where(np.abs(dx) < PARALLEL_EPS, PARALLEL_EPS, dx)
        iy = 1.0 / np.where(np.abs(dy) < PARALLEL_EPS, PARALLEL_EPS, dy)
        iz = 1.0 / np.where(np.abs(dz) < PARALLEL_EPS, PARALLEL_EPS, dz)
    tx1, tx2 = (-hx - ox) * ix, (hx - ox) * ix
    ty1, ty2 = (-hy - oy) * iy, (hy - oy) * iy
    tz1, tz2 = z0 * iz, z1 * iz
    near = np.stack([np.minimum(tx1, tx2), np.minimum(ty1, ty2), np.minimum(tz1, tz2)])
    far = np.minimum(np.minimum(np.maximum(tx1, tx2), np.maximum(ty1, ty2)), np.maximum(tz1, tz2))
    axis = near.argmax(axis=0)
    t_near = near.max(axis=0)
    hit = (t_near <= far) & (t_near > 0)
    comp = np.stack([dx, dy, dz])
    cos_inc = np.abs(np.take_along_axis(comp, axis[None], axis=0)[0])
    return np.where(hit, t_near, NO_HIT), cos_inc


def _hit_cylinders(p: np.ndarray, d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Upright cylinders: lateral surface and top cap (the bottom cap rests on the ground)."""
    cx, cy, z0, z1, r = p.T
    dx, dy, dz = d[:, 0], d[:, 1], d[:, 2]
    ox, oy = -cx, -cy
    a = dx * dx + dy * dy
    b = ox * dx + oy * dy
    c = ox * ox + oy * oy - r * r
    disc = b * b - a * c
    with np.errstate(invalid="ignore", divide="ignore"):
        t_side = (-b - np.sqrt(disc)) / a
        z_side = t_side * dz
        side_ok = (disc >= 0) & (a > PARALLEL_EPS) & (t_side > 0) & (z_side >= z0) & (z_side <= z1) & (c > 0)
        t_side = np.where(side_ok, t_side, NO_HIT)
        cos_side = np.abs((ox + t_side * dx) * dx + (oy + t_side * dy) * dy) / r
        t_cap = z1 / np.where(np.abs(dz) < PARALLEL_EPS, -PARALLEL_EPS, dz)
        qx, qy = ox + t_cap * dx, oy + t_cap * dy
        cap_ok = (dz < 0) & (z1 < 0) & (t_cap > 0) & (qx * qx + qy * qy <= r * r)
    t_cap = np.where(cap_ok, t_cap, NO_HIT)
    use_cap = t_cap < t_side
    return np.where(use_cap, t_cap, t_side), np.where(use_cap, np.abs(dz), np.nan_to_num(cos_side))


def _hit_spheroids(p: np.ndarray, d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Spheroids with a vertical axis: scale z by r/rz to make a sphere, intersect, scale back."""
    cx, cy, cz, r, rz = p.T
    k = r / rz
    ox, oy, oz = -cx, -cy, -cz * k
    dx, dy, dz = d[:, 0], d[:, 1], d[:, 2] * k
    a = dx * dx + dy * dy + dz * dz
    b = ox * dx + oy * dy + oz * dz
    c = ox * ox + oy * oy + oz * oz - r * r
    disc = b * b - a * c
    with np.errstate(invalid="ignore"):
        t = (-b - np.sqrt(disc)) / a
    ok = (disc >= 0) & (t > 0) & (c > 0)
    t = np.where(ok, t, NO_HIT)
    # Gradient of the implicit surface at the hit, in the original (unscaled) frame (NaN where no hit).
    with np.errstate(invalid="ignore"):
        nx, ny = -cx + t * d[:, 0], -cy + t * d[:, 1]
        nz = (-cz + t * d[:, 2]) * k * k
        cos_inc = np.abs(nx * d[:, 0] + ny * d[:, 1] + nz * d[:, 2]) / np.sqrt(nx * nx + ny * ny + nz * nz)
    return t, np.nan_to_num(cos_inc)


_HITTERS = {BOX_FIELDS: _hit_boxes, CYLINDER_FIELDS: _hit_cylinders, SPHEROID_FIELDS: _hit_spheroids}


def _hit_ground(ground: Ground, dirs: np.ndarray, sensor_xyz: tuple[float, float, float],
                rot: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Intersect every ray with the ground; returns t, cos incidence and ground material.

    A plane is intersected exactly. With a height raster, the ground's tangent plane at the sensor gives a
    first range, refined by Newton steps on ``z(t) - height(x(t), y(t))``; rays that do not converge onto
    the terrain within ``GROUND_TOLERANCE`` have no ground hit (the terrain is smooth: road grades).
    """
    x0, y0, z0 = sensor_xyz
    if ground.height_map is None:
        gx, gy, h0 = ground.gx, ground.gy, float(ground.height(x0, y0))
    else:
        h_arr, gx_arr, gy_arr = ground.height_and_slope(np.array([x0]), np.array([y0]))
        gx, gy, h0 = float(gx_arr[0]), float(gy_arr[0]), float(h_arr[0])
    # Plane in the sensor frame: p_z - a p_x - b p_y = h.
    a = gx * rot[0, 0] + gy * rot[1, 0]
    b = gx * rot[0, 1] + gy * rot[1, 1]
    h = h0 - z0
    denom = dirs[:, 2] - a * dirs[:, 0] - b * dirs[:, 1]
    with np.errstate(divide="ignore", invalid="ignore"):
        t = h / denom
    t = np.where((t > 0) & np.isfinite(t), t, NO_HIT)
    cos_inc = np.abs(denom) / math.sqrt(1.0 + a * a + b * b)
    if ground.height_map is not None:
        t, cos_inc = _refine_on_terrain(ground, dirs, sensor_xyz, rot, t)
    hit = np.isfinite(t)
    material = np.full(len(dirs), ground.default_material, dtype=np.int16)
    if hit.any():
        local = dirs[hit, :2] * t[hit, None]
        world = local @ rot.T
        material[hit] = ground.material_at(world[:, 0] + x0, world[:, 1] + y0)
    return t, cos_inc, material


def _refine_on_terrain(ground: Ground, dirs: np.ndarray, sensor_xyz: tuple[float, float, float],
                       rot: np.ndarray, t_plane: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Newton steps from the tangent-plane ranges onto the height raster (see ``_hit_ground``)."""
    x0, y0, z0 = sensor_xyz
    t_out = np.full(len(dirs), NO_HIT)
    cos_out = np.zeros(len(dirs))
    ids = np.nonzero(np.isfinite(t_plane))[0]
    if len(ids) == 0:
        return t_out, cos_out
    horizontal = dirs[ids, :2] @ rot.T
    dx, dy, dz = horizontal[:, 0], horizontal[:, 1], dirs[ids, 2]
    t = t_plane[ids].copy()
    for _ in range(GROUND_NEWTON_STEPS):
        h, hx, hy = ground.height_and_slope(x0 + t * dx, y0 + t * dy)
        f = z0 + t * dz - h
        slope = dz - hx * dx - hy * dy
        with np.errstate(divide="ignore", invalid="ignore"):
            step = np.where(slope < -PARALLEL_EPS, f / slope, 0.0)
        t = np.maximum(t - step, 0.0)
    h, hx, hy = ground.height_and_slope(x0 + t * dx, y0 + t * dy)
    ok = (np.abs(z0 + t * dz - h) < GROUND_TOLERANCE) & (t > 0)
    normal = np.stack([-hx, -hy, np.ones_like(hx)], axis=1)
    cos = np.abs(normal[:, 0] * dx + normal[:, 1] * dy + normal[:, 2] * dz) / np.linalg.norm(normal, axis=1)
    t_out[ids[ok]] = t[ok]
    cos_out[ids[ok]] = cos[ok]
    return t_out, cos_out


def cast(scene: Scene, pattern: RayPattern, x: float, y: float, z: float, yaw: float,
         max_range: float, dirs: np.ndarray | None = None, extra: Scene | None = None,
         tilt: np.ndarray | None = None) -> Hits:
    """Nearest hit of every ray of ``pattern`` fired by a sensor at ``(x, y, z)`` with heading ``yaw``.

    Args:
        scene: the world (its grid prunes everything farther than ``max_range``).
        dirs: ``pattern.directions()``, passed in to reuse it across frames.
        extra: a few more primitives (this frame's movables), tested without grid pruning.
        tilt: (3, 3) rotation of the sensor's roll and pitch (sensor frame -> level frame with the same
            yaw); the rays keep their ids, only their directions in the world change.
    """
    if dirs is None:
        dirs = pattern.directions()
    tilt_rad = 0.0
    if tilt is not None:
        dirs = dirs @ np.asarray(tilt, dtype=np.float64).T
        # Rotation angle of the tilt: no ray direction moves by more than this.
        tilt_rad = math.acos(min(max(0.5 * (float(np.trace(tilt)) - 1.0), -1.0), 1.0))
    near = scene.near(x, y, max_range)
    if extra is not None:
        near = near.with_extra(extra)
    local, rot = to_sensor_frame(near, x, y, z, yaw)
    t_best, cos_best, mat_best = _hit_ground(scene.ground, dirs, (x, y, z), rot)
    obj_best = np.full(len(dirs), -1, dtype=np.int32)
    for prims in local.kinds():
        prim_ids, ray_ids = _candidate_pairs(prims, pattern, tilt_rad)
        hitter = _HITTERS[prims.fields]
        for lo in range(0, len(prim_ids), PAIR_CHUNK):
            pid, rid = prim_ids[lo:lo + PAIR_CHUNK], ray_ids[lo:lo + PAIR_CHUNK]
            t, cos_inc = hitter(prims.params[pid], dirs[rid])
            hit = t < NO_HIT
            pid, rid, t, cos_inc = pid[hit], rid[hit], t[hit], cos_inc[hit]
            # Nearest per ray within the chunk, then against the best so far.
            order = np.lexsort((t, rid))
            rid_s = rid[order]
            first = np.ones(len(order), dtype=bool)
            first[1:] = rid_s[1:] != rid_s[:-1]
            win = order[first]
            better = t[win] < t_best[rid[win]]
            win = win[better]
            r = rid[win]
            t_best[r] = t[win]
            cos_best[r] = cos_inc[win]
            mat_best[r] = prims.material[pid[win]]
            obj_best[r] = prims.obj[pid[win]]
    within = t_best <= max_range
    t_best = np.where(within, t_best, NO_HIT)
    return Hits(t_best, np.clip(cos_best, 0.0, 1.0), mat_best, obj_best)
