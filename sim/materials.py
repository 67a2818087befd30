"""Surface materials: an id per primitive or ground cell, and the reflectance the sensor model reads.

Reflectances are diffuse albedos at 905 nm, rough figures chosen so that the simulated intensity
histogram resembles a KITTI HDL-64E scan (see docs/sim.md); ``dark`` marks surfaces that often give no
return at grazing incidence (glass, dark paint); ``porous`` marks foliage, which rays enter before they
return (the range scatters behind the crown's surface) or pass through.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Material:
    name: str
    albedo: float
    dark: bool = False
    porous: bool = False


MATERIALS: tuple[Material, ...] = (
    Material("asphalt", 0.36),
    Material("lane_marking", 0.96),
    Material("sidewalk", 0.48),
    Material("terrain", 0.41),
    Material("plaster", 0.54),
    Material("brick", 0.43),
    Material("glass", 0.12, dark=True),
    Material("bark", 0.36),
    Material("foliage", 0.43, porous=True),
    Material("metal_pole", 0.54),
    Material("sign", 0.98),
    Material("fence", 0.42),
    Material("car_paint", 0.34, dark=True),
    Material("car_glass", 0.10, dark=True),
    Material("clothing", 0.36),
    Material("concrete_wall", 0.50),
)

MATERIAL_ID: dict[str, int] = {m.name: i for i, m in enumerate(MATERIALS)}
ALBEDO: np.ndarray = np.array([m.albedo for m in MATERIALS], dtype=np.float64)
DARK: np.ndarray = np.array([m.dark for m in MATERIALS], dtype=bool)
POROUS: np.ndarray = np.array([m.porous for m in MATERIALS], dtype=bool)


def mid(name: str) -> int:
    """Material id by name (KeyError on an unknown name)."""
    return MATERIAL_ID[name]
