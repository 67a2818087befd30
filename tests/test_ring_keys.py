"""The service's ring-key cache (service/ring_keys.py): same keys as Scan Context, bounded, least recently
used out first."""

import numpy as np
import pytest

from model.baselines.scan_context import ScanContext
from model.range_image import PRESETS, project
from service.ring_keys import RingKeyCache, query_ring_key
from tests.scenes import scene_points

SPEC = PRESETS["VLP-16"]


def _images(n: int) -> list[np.ndarray]:
    return [project(scene_points(SPEC, seed=s), SPEC).range for s in range(n)]


def test_keys_match_scan_context_and_are_reused() -> None:
    images = _images(3)
    cache = RingKeyCache(max_entries=10)
    keys = cache.keys_for([7, 8, 9], images, SPEC)
    expected = ScanContext(SPEC).ring_keys(np.stack(images))
    np.testing.assert_allclose(keys, expected, rtol=1e-6)
    assert keys.dtype == np.float32 and cache.computed == 3
    # a second call with the ids in another order and one new id computes only the new one
    more = cache.keys_for([9, 7, 11], [images[2], images[0], images[1]], SPEC)
    np.testing.assert_allclose(more, expected[[2, 0, 1]], rtol=1e-6)
    assert cache.computed == 4 and len(cache) == 4
    np.testing.assert_allclose(query_ring_key(images[1], SPEC), expected[1], rtol=1e-12)


def test_cache_is_bounded_and_drops_the_least_recently_used() -> None:
    images = _images(3)
    cache = RingKeyCache(max_entries=2)
    cache.keys_for([1, 2], images[:2], SPEC)
    cache.keys_for([1], images[:1], SPEC)  # 1 is now more recent than 2
    cache.keys_for([3], images[2:], SPEC)  # evicts 2
    assert len(cache) == 2 and cache.computed == 3
    cache.keys_for([1, 3], [images[0], images[2]], SPEC)
    assert cache.computed == 3  # both still cached
    cache.keys_for([2], images[1:2], SPEC)
    assert cache.computed == 4  # 2 had to be computed again
    with pytest.raises(ValueError, match="max_entries"):
        RingKeyCache(0)
