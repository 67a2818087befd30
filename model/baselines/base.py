"""The common interface of place descriptors, learned or hand-crafted, so evaluation can swap them.

A descriptor maps one range image ``[H, W]`` (metres, -1 empty) to an array; ``distance`` ranks pairs
(lower = more similar). Descriptors that also give the relative yaw implement ``relative_yaw``.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Protocol, runtime_checkable

import numpy as np

if TYPE_CHECKING:
    from model.checkpoint import LoadedModel


@runtime_checkable
class PlaceDescriptor(Protocol):
    name: str

    def describe(self, range_image: np.ndarray) -> np.ndarray:
        """One range image ``[H, W]`` -> descriptor."""
        ...

    def distance(self, a: np.ndarray, b: np.ndarray) -> float:
        """Dissimilarity of two descriptors (lower = more likely the same place)."""
        ...


@runtime_checkable
class YawDescriptor(PlaceDescriptor, Protocol):
    def relative_yaw(self, query: np.ndarray, ref: np.ndarray) -> float:
        """Degrees in (-180, 180]: the query scan is the reference scan rotated by this about z."""
        ...


class NetworkDescriptor:
    """A trained network (CCTNet or the OverlapTransformer-style baseline) behind ``PlaceDescriptor``.

    ``distance = 1 - Sim`` (Eq. 11) on the L2-normalised descriptors.
    """

    def __init__(self, model: LoadedModel, name: str | None = None) -> None:
        self.model = model
        self.name = name or model.config.arch

    def describe(self, range_image: np.ndarray) -> np.ndarray:
        descriptors, _ = self.model.encode(np.asarray(range_image, dtype=np.float32)[None])
        return descriptors[0]

    def distance(self, a: np.ndarray, b: np.ndarray) -> float:
        cos = float(np.dot(a, b) / max(np.linalg.norm(a) * np.linalg.norm(b), np.finfo(np.float32).tiny))
        return 1.0 - 0.5 * (cos + 1.0)
