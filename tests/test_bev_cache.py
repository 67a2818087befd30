"""The per-map cache of BEV grids (service/bev_cache.py) and its use by the service's re-ranking."""

import numpy as np
import pytest

from service.bev_cache import BevGridCache
from service.index import Entry, MapIndex


def _grid(seed: int, cells: int = 40) -> np.ndarray:
    return (np.random.default_rng(seed).random((cells, cells)) < 0.2).astype(np.float32)


def test_grids_come_back_exactly_and_the_least_recently_used_go_first() -> None:
    cache = BevGridCache(capacity=3, cells=40)
    cache.put_many({1: _grid(1), 2: _grid(2), 3: _grid(3)})
    got = cache.get_many([1, 2, 3, 9])
    assert sorted(got) == [1, 2, 3]  # 9 was never held
    for kid in (1, 2, 3):
        assert got[kid].dtype == np.float32
        np.testing.assert_array_equal(got[kid], _grid(kid))
    cache.get_many([1])  # 1 is now the most recently used, 2 the least
    cache.put_many({4: _grid(4)})
    assert sorted(cache.get_many([1, 2, 3, 4])) == [1, 3, 4] and len(cache) == 3
    cache.discard([3, 77])
    assert sorted(cache.get_many([1, 3, 4])) == [1, 4]
    cache.clear()
    assert len(cache) == 0


def test_capacity_zero_holds_nothing_and_bad_grids_are_refused() -> None:
    off = BevGridCache(capacity=0, cells=40)
    off.put_many({1: _grid(1)})
    assert off.get_many([1]) == {}
    cache = BevGridCache(capacity=5, cells=40)
    with pytest.raises(ValueError, match="shape"):
        cache.put_many({1: _grid(1), 2: np.zeros((39, 40))})
    assert len(cache) == 0  # nothing of a refused batch is held
    with pytest.raises(ValueError):
        BevGridCache(capacity=-1, cells=40)


def test_removing_a_keyframe_from_the_index_drops_its_grid() -> None:
    index = MapIndex(4, bev_grid_capacity=10)
    index.add([Entry(k, np.eye(4, dtype=np.float32)[k], np.zeros(3), float(k), "s") for k in (1, 2)])
    cells = index.bev_grids.cells
    index.bev_grids.put_many({1: _grid(1, cells), 2: _grid(2, cells)})
    assert index.remove([1]) == 1
    assert sorted(index.bev_grids.get_many([1, 2])) == [2]
