"""Scan Context ring keys of a map's stored range images: computed where the store holds none, and kept.

The recogniser's ring-key candidates (model/recognition/candidates.py) search the keys the index holds;
keyframes imported from a snapshot, or written before keys were kept, get theirs here at indexing time.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from model.recognition.candidates import ring_keys_of
from service import codec
from service.maps import image_spec, spec_of
from service.state import ServiceState
from service.store.base import KeyframeRecord, MapRecord

RING_KEY_CHUNK = 256  # stored range images decoded at a time when ring keys are filled in


def with_ring_keys(state: ServiceState, record: MapRecord,
                   frames: list[KeyframeRecord]) -> list[KeyframeRecord]:
    """``frames`` with the ring key of every stored range image; keys missing from the store (keyframes
    imported from a snapshot, or written before keys were kept) are computed from the images and stored."""
    missing = [kf.id for kf in frames if kf.ring_key is None and kf.has_range_image]
    if not missing:
        return frames
    spec = image_spec(state, spec_of(record))
    keys: dict[int, np.ndarray] = {}
    for start in range(0, len(missing), RING_KEY_CHUNK):
        blobs = state.store.get_range_images(missing[start:start + RING_KEY_CHUNK])
        ids = [kid for kid, blob in blobs.items() if blob is not None]
        if ids:
            images = np.stack([codec.decode_range_image(blobs[kid]) for kid in ids])
            keys.update(zip(ids, ring_keys_of(images, spec), strict=True))
    state.store.set_ring_keys(keys)
    return [replace(kf, ring_key=keys[kf.id]) if kf.id in keys else kf for kf in frames]
