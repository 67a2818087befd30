"""Surface materials: an id per primitive or ground cell, and the reflectance the sensor model reads.

Reflectances are diffuse albedos at 905 nm, rough figures chosen so that the simulated intensity
histogram resembles a KITTI HDL-64E scan (see docs/sim.md); ``dark`` marks surfaces that often give no
return at grazing incidence (glass, dark paint).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Material:
    name: str
    albedo: float
    dark: bool = False


MATERIALS: tuple[Material, ...] = (
    Material("asphalt", 0.16),
    Material("lane_marking", 0.55),
    Material("sidewalk", 0.30),
    Material("terrain", 0.26),
    Material("plaster", 0.38),
    Material("brick", 0.28),
    Material("glass", 0.08, dark=True),
    Material("bark", 0.22),
    Material("foliage", 0.32),
    Material("metal_pole", 0.40),
    Material("sign", 0.85),
    Material("fence", 0.30),
    Material("car_paint", 0.22, dark=True),
    Material("car_glass", 0.06, dark=True),
    Material("clothing", 0.24),
    Material("concrete_wall", 0.34),
)

MATERIAL_ID: dict[str, int] = {m.name: i for i, m in enumerate(MATERIALS)}
ALBEDO: np.ndarray = np.array([m.albedo for m in MATERIALS], dtype=np.float64)
DARK: np.ndarray = np.array([m.dark for m in MATERIALS], dtype=bool)


def mid(name: str) -> int:
    """Material id by name (KeyError on an unknown name)."""
    return MATERIAL_ID[name]
