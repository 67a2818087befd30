"""Procedural towns: a road graph with blocks, curves and dead ends, and the static things along it.

Generation, deterministic from a seed:

1. Road graph: a jittered grid of intersections, some links removed (keeping the graph connected),
   some links bent into curves, plus dead ends (spurs out of the town and cul-de-sacs into blocks).
2. Street frontage per side of every link, from a *template* (a sequence of buildings with footprint,
   height, setback, gap and material, the spacing of trees, poles, fences and parked cars). Several
   streets reuse the same few templates, which makes look-alike places (perceptual aliasing).
3. Anything that would intrude on another road is dropped; the ground is an inclined plane whose
   material (asphalt, lane markings, sidewalk, terrain) comes from a raster around the roads.

Free parking slots are kept for ``sim.movables``, which fills them differently on every visit.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field, replace

import numpy as np

from sim.materials import mid
from sim.scene import Ground, PrimitiveBuilder, Scene

# Spacing (metres) of the samples of a road polyline.
ROAD_SAMPLE_STEP: float = 1.0
# Ground-material raster cell (metres) and its margin around the roads.
GROUND_CELL: float = 0.5
GROUND_MARGIN: float = 60.0
# Lane-marking geometry: half width of a painted line, dash period and dash length (metres).
MARKING_HALF_WIDTH: float = 0.3
DASH_PERIOD: float = 9.0
DASH_LENGTH: float = 3.0
# Length of one parking slot along the curb, metres.
PARKING_SLOT: float = 6.5
BUILDING_MATERIALS: tuple[str, ...] = ("plaster", "brick", "glass", "concrete_wall")
BUILDING_MATERIAL_WEIGHTS: tuple[float, ...] = (0.45, 0.3, 0.1, 0.15)


@dataclass(frozen=True)
class TownConfig:
    """Shape of a procedural town. Ranges are (low, high) for uniform draws; lengths in metres."""

    blocks_x: int = 8
    blocks_y: int = 8
    block_size: float = 115.0
    node_jitter: float = 9.0
    road_half_width: float = 3.6
    parking_width: float = 2.3
    sidewalk_width: float = 3.0
    edge_drop_prob: float = 0.1
    curve_prob: float = 0.25
    curve_offset: float = 16.0
    boundary_dead_ends: int = 3
    cul_de_sacs: int = 3
    dead_end_length: tuple[float, float] = (40.0, 75.0)
    intersection_clearance: float = 10.0
    building_width: tuple[float, float] = (8.0, 30.0)
    building_depth: tuple[float, float] = (8.0, 22.0)
    building_height: tuple[float, float] = (4.0, 26.0)
    setback: tuple[float, float] = (0.5, 8.0)
    gap: tuple[float, float] = (0.0, 9.0)
    empty_lot_prob: float = 0.1
    annex_prob: float = 0.3
    templates: int = 3
    lookalike_prob: float = 0.6
    template_buildings: int = 6
    tree_prob: float = 0.6
    tree_spacing: tuple[float, float] = (7.0, 15.0)
    pole_spacing: tuple[float, float] = (25.0, 40.0)
    fence_prob: float = 0.3
    wall_prob: float = 0.1
    static_parked_prob: float = 0.3
    sign_prob: float = 0.5
    max_slope: float = 0.02
    # Realism (all off by default, which leaves the benchmark towns and the demo's world unchanged):
    # irregular facades (street face in segments of their own setback and height, balconies, a set-back
    # top storey), tree crowns as clusters of spheroids, bushes and hedges in front of the buildings.
    facade_prob: float = 0.0
    irregular_trees: bool = False
    bush_prob: float = 0.0
    bush_spacing: tuple[float, float] = (3.0, 7.0)

    def to_dict(self) -> dict:
        return asdict(self)


@dataclass
class RoadGraph:
    """Intersections ``nodes`` (n, 2) and links ``edges`` [(u, v)] with their polylines (u -> v)."""

    nodes: np.ndarray
    edges: list[tuple[int, int]]
    polylines: list[np.ndarray]
    grid_ids: dict[tuple[int, int], int] = field(default_factory=dict)

    def degree(self) -> np.ndarray:
        deg = np.zeros(len(self.nodes), dtype=int)
        for u, v in self.edges:
            deg[u] += 1
            deg[v] += 1
        return deg


@dataclass
class Town:
    """A generated town: its static scene, road graph, free parking slots (x, y, yaw) and config."""

    config: TownConfig
    seed: int
    scene: Scene
    graph: RoadGraph
    parking_slots: np.ndarray

    @property
    def curb_offset(self) -> float:
        """Distance from a road's centreline to the curb (end of the parking lane)."""
        return self.config.road_half_width + self.config.parking_width


def _resample(poly: np.ndarray, step: float) -> np.ndarray:
    seg = np.linalg.norm(np.diff(poly, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    n = max(int(math.ceil(s[-1] / step)), 1)
    t = np.linspace(0.0, s[-1], n + 1)
    return np.stack([np.interp(t, s, poly[:, 0]), np.interp(t, s, poly[:, 1])], axis=1)


def polyline_frames(poly: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Arc length, unit tangents and left normals at the vertices of a polyline."""
    seg = np.diff(poly, axis=0)
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(seg, axis=1))])
    tan = np.gradient(poly, axis=0)
    tan /= np.maximum(np.linalg.norm(tan, axis=1, keepdims=True), 1e-12)
    normal = np.stack([-tan[:, 1], tan[:, 0]], axis=1)
    return s, tan, normal


def _connected(n: int, edges: list[tuple[int, int]]) -> bool:
    adj: list[list[int]] = [[] for _ in range(n)]
    for u, v in edges:
        adj[u].append(v)
        adj[v].append(u)
    seen = {0}
    stack = [0]
    while stack:
        for w in adj[stack.pop()]:
            if w not in seen:
                seen.add(w)
                stack.append(w)
    return len(seen) == n


def build_road_graph(cfg: TownConfig, rng: np.random.Generator) -> RoadGraph:
    """Jittered grid, links dropped while connected, curves, dead ends (see module docstring)."""
    nx, ny = cfg.blocks_x + 1, cfg.blocks_y + 1
    nodes, grid_ids = [], {}
    for i in range(nx):
        for j in range(ny):
            grid_ids[(i, j)] = len(nodes)
            nodes.append([i * cfg.block_size + rng.uniform(-1, 1) * cfg.node_jitter,
                          j * cfg.block_size + rng.uniform(-1, 1) * cfg.node_jitter])
    edges = [(grid_ids[(i, j)], grid_ids[(i + 1, j)]) for i in range(nx - 1) for j in range(ny)]
    edges += [(grid_ids[(i, j)], grid_ids[(i, j + 1)]) for i in range(nx) for j in range(ny - 1)]
    edges_initial = tuple(edges)
    for k in rng.permutation(len(edges)).tolist():
        drop = edges_initial[k]
        if rng.random() < cfg.edge_drop_prob:
            trial = [e for e in edges if e != drop]
            if _connected(len(nodes), trial):
                edges = trial
    pts = np.array(nodes, dtype=np.float64)
    polylines = []
    for u, v in edges:
        a, b = pts[u], pts[v]
        if rng.random() < cfg.curve_prob:
            d = b - a
            bend = rng.uniform(-1, 1) * cfg.curve_offset
            ctrl = 0.5 * (a + b) + np.array([-d[1], d[0]]) / np.linalg.norm(d) * bend
            t = np.linspace(0.0, 1.0, 40)[:, None]
            poly = (1 - t) ** 2 * a + 2 * (1 - t) * t * ctrl + t ** 2 * b
        else:
            poly = np.stack([a, b])
        polylines.append(_resample(poly, ROAD_SAMPLE_STEP))
    graph = RoadGraph(pts, list(edges), polylines, grid_ids)
    _add_dead_ends(graph, cfg, rng)
    return graph


def _add_dead_ends(graph: RoadGraph, cfg: TownConfig, rng: np.random.Generator) -> None:
    centre = graph.nodes.mean(axis=0)
    nodes = list(graph.nodes)
    boundary = [n for (i, j), n in graph.grid_ids.items()
                if (i in (0, cfg.blocks_x) or j in (0, cfg.blocks_y))
                and not (i in (0, cfg.blocks_x) and j in (0, cfg.blocks_y))]
    for n in rng.choice(boundary, size=min(cfg.boundary_dead_ends, len(boundary)), replace=False):
        out = graph.nodes[n] - centre
        i, j = next(k for k, v in graph.grid_ids.items() if v == n)
        direction = np.array([np.sign(out[0]) if i in (0, cfg.blocks_x) else 0.0,
                              np.sign(out[1]) if j in (0, cfg.blocks_y) else 0.0])
        leaf = graph.nodes[n] + direction * rng.uniform(*cfg.dead_end_length)
        nodes.append(leaf)
        graph.edges.append((int(n), len(nodes) - 1))
        graph.polylines.append(_resample(np.stack([graph.nodes[n], leaf]), ROAD_SAMPLE_STEP))
    # Cul-de-sacs: split a straight link at its middle and run a spur into the block.
    straight = [k for k, p in enumerate(graph.polylines) if len(p) > 2 and _is_straight(p)]
    for k in rng.choice(straight, size=min(cfg.cul_de_sacs, len(straight)), replace=False):
        u, v = graph.edges[k]
        poly = graph.polylines[k]
        mid_pt = poly[len(poly) // 2]
        nodes.append(mid_pt)
        m = len(nodes) - 1
        d = poly[-1] - poly[0]
        side = np.array([-d[1], d[0]]) / np.linalg.norm(d) * rng.choice([-1.0, 1.0])
        leaf = mid_pt + side * min(rng.uniform(*cfg.dead_end_length), 0.4 * cfg.block_size)
        nodes.append(leaf)
        graph.edges[k] = (u, m)
        graph.polylines[k] = poly[: len(poly) // 2 + 1]
        graph.edges.append((m, v))
        graph.polylines.append(poly[len(poly) // 2:])
        graph.edges.append((m, len(nodes) - 1))
        graph.polylines.append(_resample(np.stack([mid_pt, leaf]), ROAD_SAMPLE_STEP))
    graph.nodes = np.array(nodes, dtype=np.float64)


def _is_straight(poly: np.ndarray) -> bool:
    d = poly[-1] - poly[0]
    return float(np.linalg.norm(d)) > 0.999 * float(np.linalg.norm(np.diff(poly, axis=0), axis=1).sum())


@dataclass(frozen=True)
class Frontage:
    """One street side's template: buildings repeated along the side, plus street furniture spacing."""

    # (width, depth, height, setback, gap, material, annex) per building
    buildings: tuple[tuple[float, float, float, float, float, int, bool], ...]
    tree_spacing: float | None
    pole_spacing: float
    fence_height: float | None
    wall: bool
    parked_prob: float
    bush_spacing: float | None = None


def _random_frontage(cfg: TownConfig, rng: np.random.Generator) -> Frontage:
    mats = [mid(m) for m in BUILDING_MATERIALS]
    buildings = []
    for _ in range(cfg.template_buildings):
        buildings.append((rng.uniform(*cfg.building_width), rng.uniform(*cfg.building_depth),
                          rng.uniform(*cfg.building_height), rng.uniform(*cfg.setback),
                          rng.uniform(*cfg.gap) if rng.random() > cfg.empty_lot_prob else 25.0,
                          int(rng.choice(mats, p=BUILDING_MATERIAL_WEIGHTS)),
                          bool(rng.random() < cfg.annex_prob)))
    fr = Frontage(tuple(buildings),
                  rng.uniform(*cfg.tree_spacing) if rng.random() < cfg.tree_prob else None,
                  rng.uniform(*cfg.pole_spacing),
                  rng.uniform(1.0, 2.2) if rng.random() < cfg.fence_prob else None,
                  bool(rng.random() < cfg.wall_prob),
                  cfg.static_parked_prob * rng.uniform(0.3, 1.7))
    if cfg.bush_prob > 0 and rng.random() < cfg.bush_prob:  # no draw when off: default towns unchanged
        fr = replace(fr, bush_spacing=float(rng.uniform(*cfg.bush_spacing)))
    return fr


class _Placer:
    """Places objects beside a polyline and rejects those that would stand on another road."""

    def __init__(self, town_cfg: TownConfig, road_points: np.ndarray, ground: Ground) -> None:
        from scipy.spatial import cKDTree

        self.cfg = town_cfg
        self.tree = cKDTree(road_points)
        self.ground = ground
        self.b = PrimitiveBuilder()

    def clear_of_roads(self, pts: np.ndarray, clearance: float) -> bool:
        dist, _ = self.tree.query(pts)
        return bool(np.all(dist >= clearance))

    def footprint(self, x: float, y: float, hx: float, hy: float, yaw: float) -> np.ndarray:
        c, s = math.cos(yaw), math.sin(yaw)
        sx = np.array([1, 1, -1, -1, 0, 1, -1, 0, 0])
        sy = np.array([1, -1, -1, 1, 0, 0, 0, 1, -1])
        return np.stack([x + sx * hx * c - sy * hy * s, y + sx * hx * s + sy * hy * c], axis=1)


def add_car(b: PrimitiveBuilder, x: float, y: float, yaw: float, ground_z: float, obj: int,
            rng: np.random.Generator) -> None:
    """A car as a body box (raised, so low rays pass beneath) and a narrower glass cabin box."""
    length, width = rng.uniform(3.9, 4.9), rng.uniform(1.7, 1.95)
    body_top = rng.uniform(0.9, 1.1)
    b.box(x, y, ground_z + 0.3, ground_z + body_top, 0.5 * length, 0.5 * width, yaw, mid("car_paint"), obj)
    back = rng.uniform(-0.4, 0.1)
    c, s = math.cos(yaw), math.sin(yaw)
    b.box(x + back * c, y + back * s, ground_z + body_top, ground_z + body_top + rng.uniform(0.4, 0.6),
          0.28 * length, 0.45 * width, yaw, mid("car_glass"), obj)


def add_irregular_building(b: PrimitiveBuilder, c: np.ndarray, yaw: float, n: np.ndarray, w: float, d: float,
                           h: float, z: float, mat: int, rng: np.random.Generator) -> None:
    """A building of ``w`` x ``d`` x ``h`` at ``c`` (street side towards ``-n``) whose street face is not a
    plane: 2-4 segments, each with its own setback (0-2 m) and height, balconies on some floors and a
    set-back top storey on some segments."""
    along = np.array([math.cos(yaw), math.sin(yaw)])
    segments = int(rng.integers(2, 5))
    seg_w = w / segments
    for k in range(segments):
        back = rng.uniform(0.0, min(2.0, 0.4 * d))
        depth = d - back
        hk = h * rng.uniform(0.75, 1.15)
        centre = c + along * (-0.5 * w + (k + 0.5) * seg_w) + n * (0.5 * back)
        b.box(centre[0], centre[1], z - 0.5, z + hk, 0.5 * seg_w, 0.5 * depth, yaw, mat)
        face = centre - n * (0.5 * depth)
        if hk > 6.0 and rng.random() < 0.5:  # balconies: slabs with a railing, one per floor
            width = seg_w * rng.uniform(0.4, 0.8)
            out = rng.uniform(0.8, 1.5)
            slab = face - n * (0.5 * out)
            for floor in np.arange(3.0, hk - 2.0, 3.0):
                b.box(slab[0], slab[1], z + floor, z + floor + 1.0, 0.5 * width, 0.5 * out, yaw,
                      mid("concrete_wall"))
        if hk > 8.0 and rng.random() < 0.4:  # a top storey set back from the street face
            top = centre + n * 1.5
            b.box(top[0], top[1], z + hk, z + hk + rng.uniform(2.5, 3.2), 0.45 * seg_w, 0.5 * depth - 1.5,
                  yaw, mat)


def add_crown_cluster(b: PrimitiveBuilder, x: float, y: float, cz: float, r: float, rz: float,
                      rng: np.random.Generator) -> None:
    """An irregular tree crown: 3-6 overlapping foliage spheroids around ``(x, y, cz)``."""
    for _ in range(int(rng.integers(3, 7))):
        ox, oy = rng.normal(0.0, 0.35 * r, 2)
        oz = rng.normal(0.0, 0.3 * rz)
        b.spheroid(x + ox, y + oy, cz + oz, r * rng.uniform(0.45, 0.8), rz * rng.uniform(0.5, 0.85),
                   mid("foliage"))


def add_bush(b: PrimitiveBuilder, x: float, y: float, ground_z: float, rng: np.random.Generator) -> None:
    """A bush: 2-5 small foliage spheroids resting on the ground, an irregular clump 0.5-1.8 m high."""
    for _ in range(int(rng.integers(2, 6))):
        r = rng.uniform(0.35, 0.9)
        rz = r * rng.uniform(0.6, 1.1)
        ox, oy = rng.normal(0.0, 0.5, 2)
        b.spheroid(x + ox, y + oy, ground_z + rz * rng.uniform(0.4, 0.9), r, rz, mid("foliage"))


def _place_side(pl: _Placer, poly: np.ndarray, side: float, fr: Frontage, rng: np.random.Generator,
                slots: list[tuple[float, float, float]]) -> None:
    cfg = pl.cfg
    s, tan, nrm = polyline_frames(poly)
    length = s[-1]
    curb = cfg.road_half_width + cfg.parking_width
    lot = curb + cfg.sidewalk_width
    clear = cfg.intersection_clearance + cfg.road_half_width

    def at(u: float) -> tuple[np.ndarray, float, np.ndarray]:
        p = np.array([np.interp(u, s, poly[:, 0]), np.interp(u, s, poly[:, 1])])
        t = np.array([np.interp(u, s, tan[:, 0]), np.interp(u, s, tan[:, 1])])
        n = np.array([-t[1], t[0]]) / max(float(np.linalg.norm(t)), 1e-12)
        return p, math.atan2(t[1], t[0]), n * side

    g = pl.ground
    b = pl.b
    # Buildings (or a wall) along the lot line.
    u, k = clear, 0
    if fr.wall:
        while u + 10.0 < length - clear:
            p, yaw, n = at(u + 5.0)
            c = p + n * (lot + 0.3)
            if pl.clear_of_roads(pl.footprint(c[0], c[1], 5.0, 0.15, yaw), lot - 0.5):
                z = float(g.height(*c))
                b.box(c[0], c[1], z, z + rng.uniform(2.2, 3.2), 5.0, 0.15, yaw, mid("concrete_wall"))
            u += 10.0
    else:
        while u < length - clear:
            w, d, h, setback, gap, mat, annex = fr.buildings[k % len(fr.buildings)]
            k += 1
            if u + w > length - clear:
                break
            p, yaw, n = at(u + 0.5 * w)
            c = p + n * (lot + setback + 0.5 * d)
            if pl.clear_of_roads(pl.footprint(c[0], c[1], 0.5 * w, 0.5 * d, yaw), lot - 0.5):
                z = float(g.height(*c))
                if cfg.facade_prob > 0 and rng.random() < cfg.facade_prob:
                    add_irregular_building(b, c, yaw, n, w, d, h, z, mat, rng)
                else:
                    b.box(c[0], c[1], z - 0.5, z + h, 0.5 * w, 0.5 * d, yaw, mat)
                if annex:
                    a = c + n * (0.5 * d + 4.0) + np.array([math.cos(yaw), math.sin(yaw)]) * 0.25 * w
                    if pl.clear_of_roads(pl.footprint(a[0], a[1], 0.25 * w, 4.0, yaw), lot - 0.5):
                        b.box(a[0], a[1], z - 0.5, z + 0.6 * h, 0.25 * w, 4.0, yaw, mat)
            if fr.fence_height is not None and setback > 1.5:
                f = p + n * (lot + 0.2)
                if pl.clear_of_roads(pl.footprint(f[0], f[1], 0.5 * w, 0.05, yaw), lot - 0.5):
                    zf = float(g.height(*f))
                    b.box(f[0], f[1], zf, zf + fr.fence_height, 0.5 * w, 0.05, yaw, mid("fence"))
            u += w + gap
    # Trees in the sidewalk.
    if fr.tree_spacing is not None:
        u = clear
        while u < length - clear:
            p, _, n = at(u)
            c = p + n * (curb + 1.0)
            if pl.clear_of_roads(c[None], curb + 0.5):
                z = float(g.height(*c))
                trunk = rng.uniform(2.0, 3.5)
                rz = rng.uniform(1.3, 2.6)
                b.cylinder(c[0], c[1], z, z + trunk, rng.uniform(0.15, 0.3), mid("bark"))
                if cfg.irregular_trees:
                    add_crown_cluster(b, c[0], c[1], z + trunk + 0.6 * rz, rng.uniform(1.5, 3.2), rz, rng)
                else:
                    b.spheroid(c[0], c[1], z + trunk + 0.6 * rz, rng.uniform(1.5, 3.2), rz, mid("foliage"))
            u += fr.tree_spacing
    # Bushes and hedges in the front yards, between the sidewalk and the buildings.
    if fr.bush_spacing is not None:
        u = clear
        while u < length - clear:
            p, _, n = at(u)
            c = p + n * (lot + rng.uniform(0.4, 1.2))
            if pl.clear_of_roads(c[None], lot):
                add_bush(b, c[0], c[1], float(g.height(*c)), rng)
            u += fr.bush_spacing * rng.uniform(0.6, 1.4)
    # Street lights at the curb, a sign near the start of the street.
    u = clear + 0.5 * fr.pole_spacing
    while u < length - clear:
        p, yaw, n = at(u)
        c = p + n * (curb + 0.4)
        if pl.clear_of_roads(c[None], curb):
            z = float(g.height(*c))
            top = rng.uniform(7.0, 9.0)
            b.cylinder(c[0], c[1], z, z + top, 0.12, mid("metal_pole"))
            arm = c - n * 1.2
            b.box(arm[0], arm[1], z + top - 0.25, z + top, 0.15, 1.2, yaw, mid("metal_pole"))
        u += fr.pole_spacing
    if length > 2 * clear and rng.random() < cfg.sign_prob:
        p, yaw, n = at(clear)
        c = p + n * (curb + 0.3)
        if pl.clear_of_roads(c[None], curb):
            z = float(g.height(*c))
            b.cylinder(c[0], c[1], z, z + 2.6, 0.04, mid("metal_pole"))
            b.box(c[0], c[1], z + 2.0, z + 2.7, 0.03, 0.35, yaw + 0.5 * math.pi, mid("sign"))
    # Parking lane: some slots hold static cars, the rest are free for the movables.
    u = clear
    while u + PARKING_SLOT < length - clear:
        p, yaw, n = at(u + 0.5 * PARKING_SLOT)
        c = p + n * (cfg.road_half_width + 0.5 * cfg.parking_width)
        heading = yaw if side < 0 else yaw + math.pi
        if pl.clear_of_roads(c[None], cfg.road_half_width + 0.5 * cfg.parking_width - 0.2):
            if rng.random() < fr.parked_prob:
                add_car(b, c[0], c[1], heading + rng.normal(0, 0.03), float(g.height(*c)), -1, rng)
            else:
                slots.append((c[0], c[1], heading))
        u += PARKING_SLOT


def _ground_materials(graph: RoadGraph, cfg: TownConfig) -> tuple[np.ndarray, tuple[float, float]]:
    """Raster of ground materials from the distance to the nearest road centreline."""
    from scipy.ndimage import distance_transform_edt

    pts = np.concatenate(graph.polylines)
    lo = pts.min(axis=0) - GROUND_MARGIN
    hi = pts.max(axis=0) + GROUND_MARGIN
    shape = (int(math.ceil((hi[1] - lo[1]) / GROUND_CELL)), int(math.ceil((hi[0] - lo[0]) / GROUND_CELL)))
    line = np.ones(shape, dtype=bool)
    arc = np.zeros(shape, dtype=np.float32)
    for poly in graph.polylines:
        fine = _resample(poly, 0.5 * GROUND_CELL)
        s = np.arange(len(fine)) * 0.5 * GROUND_CELL
        i = np.clip(((fine[:, 1] - lo[1]) / GROUND_CELL).astype(int), 0, shape[0] - 1)
        j = np.clip(((fine[:, 0] - lo[0]) / GROUND_CELL).astype(int), 0, shape[1] - 1)
        line[i, j] = False
        arc[i, j] = s
    dist, (ii, jj) = distance_transform_edt(line, return_indices=True)
    dist *= GROUND_CELL
    mat = np.full(shape, mid("terrain"), dtype=np.int16)
    curb = cfg.road_half_width + cfg.parking_width
    mat[dist < curb + cfg.sidewalk_width] = mid("sidewalk")
    mat[dist < curb] = mid("asphalt")
    centre_dash = (dist < MARKING_HALF_WIDTH) & ((arc[ii, jj] % DASH_PERIOD) < DASH_LENGTH)
    edge_line = np.abs(dist - cfg.road_half_width) < MARKING_HALF_WIDTH
    mat[centre_dash | edge_line] = mid("lane_marking")
    return mat, (float(lo[0]), float(lo[1]))


def generate_town(cfg: TownConfig, seed: int) -> Town:
    """Build a town deterministically from ``seed``."""
    rng = np.random.default_rng(seed)
    graph = build_road_graph(cfg, rng)
    slope = rng.uniform(-1, 1, 2) * cfg.max_slope
    return populate(cfg, seed, rng, graph, (0.0, float(slope[0]), float(slope[1])))


def populate(cfg: TownConfig, seed: int, rng: np.random.Generator, graph: RoadGraph,
             plane: tuple[float, float, float], road_points: np.ndarray | None = None,
             height: tuple[np.ndarray, tuple[float, float], float] | None = None) -> Town:
    """Ground, frontage and parking along the links of ``graph``.

    Args:
        plane: ground ``(g0, gx, gy)``: ``z = g0 + gx x + gy y``.
        road_points: (n, 2) points that count as road when rejecting objects (default: the links).
        height: optional ``(height_map, origin, cell)`` raster added to the plane (see ``Ground``).
    """
    mat, origin = _ground_materials(graph, cfg)
    raster = {} if height is None else {"height_map": height[0], "height_origin": height[1],
                                        "height_cell": height[2]}
    ground = Ground(plane[0], plane[1], plane[2], mid("terrain"), mat, origin, GROUND_CELL, **raster)
    placer = _Placer(cfg, np.concatenate(graph.polylines) if road_points is None else road_points, ground)
    templates = [_random_frontage(cfg, rng) for _ in range(cfg.templates)]
    slots: list[tuple[float, float, float]] = []
    for poly in graph.polylines:
        shared = rng.random() < cfg.lookalike_prob
        pick = int(rng.integers(cfg.templates))
        for side in (1.0, -1.0):
            fr = templates[pick] if shared else _random_frontage(cfg, rng)
            _place_side(placer, poly, side, fr, rng, slots)
    scene = placer.b.scene(ground)
    return Town(cfg, seed, scene, graph, np.array(slots, dtype=np.float64).reshape(-1, 3))
