"""Memo of per-edge results, keyed by the unordered pair of end points, bounded in bytes (LRU)."""

from __future__ import annotations

import threading
from collections import OrderedDict
from dataclasses import dataclass

import numpy as np

EdgeKey = tuple[float, float, float, float, float, float]


def edge_key(a: np.ndarray, b: np.ndarray) -> EdgeKey:
    """The same key for (a, b) and (b, a); positions rounded to a micrometre."""
    pa = tuple(round(float(x), 6) for x in a)
    pb = tuple(round(float(x), 6) for x in b)
    return (*min(pa, pb), *max(pa, pb))  # type: ignore[return-value]


@dataclass(frozen=True)
class EdgeRecord:
    """What one edge contributes: the triangles seen (empty if it collides) and whether it collides."""

    visible: np.ndarray  # sorted uint32 triangle IDs
    collides: bool

    @property
    def nbytes(self) -> int:
        return self.visible.nbytes + 64


class EdgeCache:
    """Thread-safe LRU cache of EdgeRecords bounded by `max_bytes`."""

    def __init__(self, max_bytes: int = 2 * 1024**3) -> None:
        self.max_bytes = max_bytes
        self._data: OrderedDict[EdgeKey, EdgeRecord] = OrderedDict()
        self._lock = threading.Lock()
        self.nbytes = 0
        self.hits = 0
        self.misses = 0

    def get(self, key: EdgeKey) -> EdgeRecord | None:
        with self._lock:
            rec = self._data.get(key)
            if rec is None:
                self.misses += 1
                return None
            self._data.move_to_end(key)
            self.hits += 1
            return rec

    def __contains__(self, key: EdgeKey) -> bool:
        with self._lock:
            return key in self._data

    def put(self, key: EdgeKey, rec: EdgeRecord) -> None:
        with self._lock:
            old = self._data.pop(key, None)
            if old is not None:
                self.nbytes -= old.nbytes
            self._data[key] = rec
            self.nbytes += rec.nbytes
            while self.nbytes > self.max_bytes and len(self._data) > 1:
                _, dropped = self._data.popitem(last=False)
                self.nbytes -= dropped.nbytes

    def __len__(self) -> int:
        return len(self._data)
