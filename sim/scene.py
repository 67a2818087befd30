"""The primitives a synthetic world is made of, and a spatial grid to find the ones near the sensor.

Every solid is one of three exact shapes, all upright (the z axis is "up" everywhere):

* oriented boxes: footprint centre ``(cx, cy)``, half extents ``(hx, hy)`` along the box's own axes,
  ``yaw`` of its x axis, vertical span ``[z0, z1]`` (buildings, walls, fences, car bodies, signs);
* vertical cylinders: axis ``(cx, cy)``, radius ``r``, span ``[z0, z1]`` (trunks, poles, pedestrians);
* spheroids: centre ``(cx, cy, cz)``, horizontal radius ``r``, vertical radius ``rz`` (tree crowns).

plus the ground, an inclined plane ``z = g0 + gx * x + gy * y``, optionally plus a smooth height raster
(terrain that follows a real trajectory's hills). Upright shapes stay upright when the
sensor yaws, which keeps every intersection routine exact and cheap.

Each primitive carries a material id (see ``sim.materials``) and an object id: ``-1`` for the static
world, ``>= 0`` for a movable object (a parked car that changes between visits, a passing car or a
pedestrian), so the simulator can count what the movables hide without writing that into the scan.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

STATIC_OBJECT: int = -1
# Grid cell edge (metres) of the spatial index; ~ the size of a town block's frontage.
DEFAULT_CELL_SIZE: float = 25.0

BOX_FIELDS = ("cx", "cy", "z0", "z1", "hx", "hy", "yaw")
CYLINDER_FIELDS = ("cx", "cy", "z0", "z1", "r")
SPHEROID_FIELDS = ("cx", "cy", "cz", "r", "rz")


@dataclass
class Primitives:
    """Struct of arrays for one kind of shape: ``params`` (n, k) float64, ``material``/``obj`` (n,) int."""

    fields: tuple[str, ...]
    params: np.ndarray
    material: np.ndarray
    obj: np.ndarray

    @classmethod
    def empty(cls, fields: tuple[str, ...]) -> Primitives:
        return cls(fields, np.zeros((0, len(fields))), np.zeros(0, np.int16), np.zeros(0, np.int32))

    def __len__(self) -> int:
        return len(self.params)

    def col(self, name: str) -> np.ndarray:
        return self.params[:, self.fields.index(name)]

    def take(self, ids: np.ndarray) -> Primitives:
        return Primitives(self.fields, self.params[ids], self.material[ids], self.obj[ids])

    def concat(self, other: Primitives) -> Primitives:
        if other.fields != self.fields:
            raise ValueError(f"cannot concatenate {self.fields} with {other.fields}")
        return Primitives(self.fields, np.concatenate([self.params, other.params]),
                          np.concatenate([self.material, other.material]),
                          np.concatenate([self.obj, other.obj]))

    def footprint_radius(self) -> np.ndarray:
        """Radius of a horizontal circle around ``(cx, cy)`` that contains the shape."""
        if self.fields == BOX_FIELDS:
            return np.hypot(self.col("hx"), self.col("hy"))
        return self.col("r")


class PrimitiveBuilder:
    """Collects primitives one by one (world generation), then freezes them into arrays."""

    def __init__(self) -> None:
        self._rows: dict[tuple[str, ...], list[tuple[list[float], int, int]]] = {
            BOX_FIELDS: [], CYLINDER_FIELDS: [], SPHEROID_FIELDS: []}

    def box(self, cx: float, cy: float, z0: float, z1: float, hx: float, hy: float, yaw: float,
            material: int, obj: int = STATIC_OBJECT) -> None:
        self._rows[BOX_FIELDS].append(([cx, cy, z0, z1, hx, hy, yaw], material, obj))

    def cylinder(self, cx: float, cy: float, z0: float, z1: float, r: float, material: int,
                 obj: int = STATIC_OBJECT) -> None:
        self._rows[CYLINDER_FIELDS].append(([cx, cy, z0, z1, r], material, obj))

    def spheroid(self, cx: float, cy: float, cz: float, r: float, rz: float, material: int,
                 obj: int = STATIC_OBJECT) -> None:
        self._rows[SPHEROID_FIELDS].append(([cx, cy, cz, r, rz], material, obj))

    def freeze(self, fields: tuple[str, ...]) -> Primitives:
        rows = self._rows[fields]
        if not rows:
            return Primitives.empty(fields)
        return Primitives(fields, np.array([r[0] for r in rows], dtype=np.float64),
                          np.array([r[1] for r in rows], dtype=np.int16),
                          np.array([r[2] for r in rows], dtype=np.int32))

    def scene(self, ground: Ground) -> Scene:
        return Scene(self.freeze(BOX_FIELDS), self.freeze(CYLINDER_FIELDS), self.freeze(SPHEROID_FIELDS),
                     ground)


@dataclass(frozen=True)
class Ground:
    """Ground ``z = g0 + gx*x + gy*y (+ height raster)`` and an optional material raster.

    ``material_map`` (H, W) int16 holds the ground material per cell of ``cell`` metres, cell (0, 0) at
    world ``origin``; outside the raster the ground is ``default_material``. ``height_map`` (H', W')
    float64, if given, holds heights added to the plane at the nodes of a grid of ``height_cell`` metres,
    node (0, 0) at ``height_origin``, interpolated bilinearly (clamped at the raster's edges).
    """

    g0: float
    gx: float
    gy: float
    default_material: int
    material_map: np.ndarray | None = None
    origin: tuple[float, float] = (0.0, 0.0)
    cell: float = 1.0
    height_map: np.ndarray | None = None
    height_origin: tuple[float, float] = (0.0, 0.0)
    height_cell: float = 1.0

    def height(self, x: np.ndarray | float, y: np.ndarray | float) -> np.ndarray | float:
        plane = self.g0 + self.gx * x + self.gy * y
        if self.height_map is None:
            return plane
        offset, _, _ = self._raster(self.height_map, x, y)
        return plane + (offset if np.ndim(offset) else float(offset))

    def height_and_slope(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Height and its derivatives d/dx, d/dy at points (arrays)."""
        x, y = np.asarray(x, dtype=np.float64), np.asarray(y, dtype=np.float64)
        plane = self.g0 + self.gx * x + self.gy * y
        if self.height_map is None:
            return plane, np.full(x.shape, self.gx), np.full(x.shape, self.gy)
        h, hx, hy = self._raster(self.height_map, x, y)
        return plane + h, self.gx + hx, self.gy + hy

    def _raster(self, hm: np.ndarray, x: np.ndarray | float, y: np.ndarray | float) -> tuple[np.ndarray, ...]:
        fx = np.clip((np.asarray(x, dtype=np.float64) - self.height_origin[0]) / self.height_cell,
                     0.0, hm.shape[1] - 1.000001)
        fy = np.clip((np.asarray(y, dtype=np.float64) - self.height_origin[1]) / self.height_cell,
                     0.0, hm.shape[0] - 1.000001)
        j, i = np.floor(fx).astype(np.int64), np.floor(fy).astype(np.int64)
        ax, ay = fx - j, fy - i
        h00, h01, h10, h11 = hm[i, j], hm[i, j + 1], hm[i + 1, j], hm[i + 1, j + 1]
        h = (h00 * (1 - ax) + h01 * ax) * (1 - ay) + (h10 * (1 - ax) + h11 * ax) * ay
        hx = ((h01 - h00) * (1 - ay) + (h11 - h10) * ay) / self.height_cell
        hy = ((h10 - h00) * (1 - ax) + (h11 - h01) * ax) / self.height_cell
        return h, hx, hy

    def material_at(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        out = np.full(np.shape(x), self.default_material, dtype=np.int16)
        if self.material_map is None:
            return out
        i = np.floor((np.asarray(y) - self.origin[1]) / self.cell).astype(np.int64)
        j = np.floor((np.asarray(x) - self.origin[0]) / self.cell).astype(np.int64)
        inside = (i >= 0) & (j >= 0) & (i < self.material_map.shape[0]) & (j < self.material_map.shape[1])
        out[inside] = self.material_map[i[inside], j[inside]]
        return out


@dataclass
class Scene:
    """All primitives of a world (or of one frame's movables) plus the ground."""

    boxes: Primitives
    cylinders: Primitives
    spheroids: Primitives
    ground: Ground
    _grid: SpatialGrid | None = field(default=None, repr=False)

    def kinds(self) -> tuple[Primitives, Primitives, Primitives]:
        return (self.boxes, self.cylinders, self.spheroids)

    def __len__(self) -> int:
        return len(self.boxes) + len(self.cylinders) + len(self.spheroids)

    def with_extra(self, extra: Scene) -> Scene:
        """This scene plus the primitives of ``extra`` (the ground of ``self`` is kept; no grid)."""
        return Scene(self.boxes.concat(extra.boxes), self.cylinders.concat(extra.cylinders),
                     self.spheroids.concat(extra.spheroids), self.ground)

    def grid(self, cell_size: float = DEFAULT_CELL_SIZE) -> SpatialGrid:
        if self._grid is None or self._grid.cell_size != cell_size:
            self._grid = SpatialGrid(self, cell_size)
        return self._grid

    def near(self, x: float, y: float, radius: float) -> Scene:
        """The primitives whose footprint may come within ``radius`` of ``(x, y)``."""
        ids = self.grid().query(x, y, radius)
        return Scene(self.boxes.take(ids[0]), self.cylinders.take(ids[1]), self.spheroids.take(ids[2]),
                     self.ground)


class SpatialGrid:
    """Uniform 2-D grid over the primitives' footprints: each cell lists the primitives overlapping it.

    A query returns every primitive registered in a cell that meets the query disc's bounding square,
    filtered by the exact footprint-circle distance, so nothing within ``radius`` is ever missed.
    """

    def __init__(self, scene: Scene, cell_size: float) -> None:
        if cell_size <= 0:
            raise ValueError(f"cell_size must be positive, got {cell_size}")
        self.cell_size = cell_size
        self._kinds = []
        for prims in scene.kinds():
            cx, cy, rad = prims.col("cx"), prims.col("cy"), prims.footprint_radius()
            self._kinds.append((cx, cy, rad, self._build(cx, cy, rad)))

    def _build(self, cx: np.ndarray, cy: np.ndarray, rad: np.ndarray) -> dict[tuple[int, int], np.ndarray]:
        cells: dict[tuple[int, int], list[int]] = {}
        s = self.cell_size
        i0, i1 = np.floor((cx - rad) / s).astype(int), np.floor((cx + rad) / s).astype(int)
        j0, j1 = np.floor((cy - rad) / s).astype(int), np.floor((cy + rad) / s).astype(int)
        for k in range(len(cx)):
            for i in range(i0[k], i1[k] + 1):
                for j in range(j0[k], j1[k] + 1):
                    cells.setdefault((i, j), []).append(k)
        return {key: np.array(v, dtype=np.int64) for key, v in cells.items()}

    def query(self, x: float, y: float, radius: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        s = self.cell_size
        i0, i1 = int(np.floor((x - radius) / s)), int(np.floor((x + radius) / s))
        j0, j1 = int(np.floor((y - radius) / s)), int(np.floor((y + radius) / s))
        out = []
        for cx, cy, rad, cells in self._kinds:
            hits = [cells[(i, j)] for i in range(i0, i1 + 1) for j in range(j0, j1 + 1) if (i, j) in cells]
            if not hits:
                out.append(np.zeros(0, dtype=np.int64))
                continue
            ids = np.unique(np.concatenate(hits))
            close = np.hypot(cx[ids] - x, cy[ids] - y) - rad[ids] <= radius
            out.append(ids[close])
        return out[0], out[1], out[2]
