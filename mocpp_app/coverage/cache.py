"""Memo of per-edge results, keyed by the unordered pair of end points, bounded in bytes (LRU)."""

from __future__ import annotations

import threading
from collections import OrderedDict
from dataclasses import dataclass

import numpy as np

EdgeKey = tuple[float, float, float, float, float, float]


def edge_keys(a: np.ndarray, b: np.ndarray) -> list[EdgeKey]:
    """The key of each edge a[i]-b[i], the same for b[i]-a[i]: its ends rounded to a micrometre,
    the lexicographically smaller first (one vectorised pass: a plan's edges are keyed per score)."""
    pa = np.round(np.asarray(a, dtype=np.float64).reshape(-1, 3), 6) + 0.0  # + 0.0: no -0.0
    pb = np.round(np.asarray(b, dtype=np.float64).reshape(-1, 3), 6) + 0.0
    differ = pa != pb
    first = np.argmax(differ, axis=1)
    rows = np.arange(len(pa))
    swap = differ.any(axis=1) & (pb[rows, first] < pa[rows, first])
    both = np.where(swap[:, None], np.hstack([pb, pa]), np.hstack([pa, pb]))
    return list(map(tuple, both.tolist()))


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
