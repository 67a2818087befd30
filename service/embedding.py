"""Scans to descriptors: decode and project off the event loop, then the micro-batching encoder."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from starlette.concurrency import run_in_threadpool

from model.range_image import LidarSpec
from service.clock import Clock
from service.decode import RawScan, decode_scan, to_range_image
from service.maps import model_image
from service.state import ServiceState


@dataclass
class Embedded:
    image: np.ndarray
    descriptor: np.ndarray
    features: np.ndarray


def _decode_all(state: ServiceState, spec: LidarSpec, scans: list[RawScan]) -> list[np.ndarray]:
    return [model_image(state, to_range_image(decode_scan(s, state.settings), spec), spec) for s in scans]


async def embed(state: ServiceState, spec: LidarSpec, scans: list[RawScan], clock: Clock) -> list[Embedded]:
    # Parsing and projecting a 100k-point scan takes tens of ms: off the event loop, like the encoder.
    images = await run_in_threadpool(_decode_all, state, spec, scans)
    clock.lap("decode")
    state.metrics.queue_depth.set(state.encoder.queue_depth + len(images))
    results = await state.encoder.encode_many(images)
    state.metrics.queue_depth.set(state.encoder.queue_depth)
    clock.lap("encode")
    return [Embedded(img, d, f) for img, (d, f) in zip(images, results, strict=True)]
