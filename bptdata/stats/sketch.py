"""Bounded, mergeable accumulators for dataset statistics: fixed-bin histograms and bottom-k
samples by a seeded hash, so memory does not grow with the dataset and shards read by parallel
workers merge to the same result."""

from __future__ import annotations

import hashlib

import numpy as np

_QUANTILES = (0.01, 0.1, 0.25, 0.5, 0.75, 0.9, 0.99)


class Hist:
    """A histogram with fixed edges plus exact count, sum, min and max (merge by addition)."""

    def __init__(self, edges: np.ndarray):
        self.edges = np.asarray(edges, dtype=np.float64)
        self.counts = np.zeros(len(self.edges) - 1, dtype=np.int64)
        self.n = 0
        self.total = 0.0
        self.lo = np.inf
        self.hi = -np.inf

    def add(self, values) -> None:
        x = np.asarray(values, dtype=np.float64)
        if not len(x):
            return
        clipped = np.clip(x, self.edges[0], self.edges[-1])
        self.counts += np.histogram(clipped, self.edges)[0]
        self.n += len(x)
        self.total += float(x.sum())
        self.lo = min(self.lo, float(x.min()))
        self.hi = max(self.hi, float(x.max()))

    def merge(self, other: Hist) -> None:
        self.counts += other.counts
        self.n += other.n
        self.total += other.total
        self.lo = min(self.lo, other.lo)
        self.hi = max(self.hi, other.hi)


def sample_key(seed: int, *parts) -> int:
    """A 64-bit pseudo-random key for an item, from the seed and the item's identity."""
    h = hashlib.blake2b(repr((seed, *parts)).encode(), digest_size=8)
    return int.from_bytes(h.digest(), "little")


class BottomK:
    """The ``size`` items with the smallest keys: a uniform sample that merges exactly.

    Keys come from :func:`sample_key` of each item's identity, so the sample is the same
    however the stream is split between workers and in whatever order the parts are merged.
    """

    def __init__(self, size: int):
        self.size = size
        self.items: list[tuple[int, object]] = []
        self.seen = 0

    def add(self, key: int, item) -> None:
        self.seen += 1
        self.items.append((key, item))
        if len(self.items) >= 2 * self.size + 64:
            self._prune()

    def _prune(self) -> None:
        self.items.sort(key=lambda kv: kv[0])
        del self.items[self.size :]

    def merge(self, other: BottomK) -> None:
        self.seen += other.seen
        self.items.extend(other.items)
        self._prune()

    def values(self) -> list:
        """The sample, in key order."""
        self._prune()
        return [item for _, item in self.items]


def summarize(hist: Hist, sample: np.ndarray, exact: bool) -> dict:
    out = {
        "count": hist.n,
        "min": hist.lo if hist.n else None,
        "max": hist.hi if hist.n else None,
        "mean": hist.total / hist.n if hist.n else None,
        "quantiles": {
            f"p{round(q * 100)}": float(np.quantile(sample, q)) if len(sample) else None
            for q in _QUANTILES
        },
        "quantiles_exact": exact,
        "hist": {"edges": hist.edges.tolist(), "counts": hist.counts.tolist()},
    }
    return out
