"""A least-recently-used cache of arrays by key, bounded in bytes and filled in batches: a place database is append
only, so what was read or derived from a stored keyframe stays true while the process lives."""

from __future__ import annotations

from collections import OrderedDict
from collections.abc import Callable, Hashable, Sequence

import numpy as np


class LruCache:
    """The arrays last used, by key, at most ``max_bytes`` of them; the least recently used go first. Held arrays
    are read-only: every caller shares them."""

    def __init__(self, max_bytes: int):
        if max_bytes < 0:
            raise ValueError(f"LruCache: max_bytes must be >= 0, got {max_bytes}")
        self.max_bytes = max_bytes
        self.nbytes = 0
        self._values: OrderedDict[Hashable, np.ndarray] = OrderedDict()

    def __len__(self) -> int:
        return len(self._values)

    def __contains__(self, key) -> bool:
        return key in self._values

    def get_many(self, keys: Sequence[Hashable], compute: Callable[[list], Sequence[np.ndarray]]) -> list[np.ndarray]:
        """The arrays of ``keys``, in order; those not held come from one call of ``compute(their keys)``."""
        missing = list(dict.fromkeys(key for key in keys if key not in self._values))
        fresh = dict(zip(missing, compute(missing), strict=True)) if missing else {}
        for key in keys:
            if key in self._values:
                self._values.move_to_end(key)
        for key, value in fresh.items():
            value = np.array(value)  # its own memory, not a view that keeps a whole batch alive
            value.flags.writeable = False
            fresh[key] = self._values[key] = value
            self.nbytes += value.nbytes
        values = [fresh[key] if key in fresh else self._values[key] for key in keys]
        while self.nbytes > self.max_bytes and self._values:
            self.nbytes -= self._values.popitem(last=False)[1].nbytes
        return values
