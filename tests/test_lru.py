"""The byte-bounded LRU cache the detector and the inter-robot agent keep decoded keyframes in."""

from __future__ import annotations

import numpy as np
import pytest

from findernet.lru import LruCache


def test_lru_cache_computes_only_what_it_lacks_and_drops_the_least_recent():
    calls = []

    def compute(keys):
        calls.append(list(keys))
        return np.stack([np.full(4, key, dtype=np.float64) for key in keys])  # 32 bytes each, one batch

    cache = LruCache(3 * 32)
    assert [v[0] for v in cache.get_many([1, 2, 1], compute)] == [1, 2, 1] and calls == [[1, 2]]
    assert [v[0] for v in cache.get_many([3, 2], compute)] == [3, 2] and calls[-1] == [3]
    cache.get_many([4], compute)  # 1 is the least recently used
    assert 1 not in cache and all(k in cache for k in (2, 3, 4)) and len(cache) == 3 and cache.nbytes == 96
    held = cache.get_many([2], compute)[0]
    assert held.base is None and not held.flags.writeable  # its own memory, shared read-only
    with pytest.raises(ValueError):
        held[0] = 0
    assert cache.get_many([5, 6, 7, 8], compute)[0][0] == 5 and len(cache) == 3  # more than fits: the newest kept
    nothing = LruCache(0)
    assert nothing.get_many([1], compute)[0][0] == 1 and len(nothing) == 0
    with pytest.raises(ValueError, match="max_bytes"):
        LruCache(-1)
