"""Near-duplicate groups: candidates by locality-sensitive hashing, an exact check, union-find.

:func:`find_groups` takes one :class:`~bptdata.neardup.Signature` per mesh and a sort key per
mesh (its source label: the order the representative is chosen in) and returns the groups.
Nothing compares all pairs:

1. Each part's MinHash sketches are cut into ``BANDS`` bands of ``ROWS`` hashes; two parts
   sharing a band's bucket are candidates (a band of empty bins makes no bucket). A bucket
   larger than ``WINDOW`` is walked as a window over its entries ordered by their next two
   bands' keys and their whole sketch (so copies sit side by side), never as all its pairs.
2. A candidate whose sketches agree in fewer than ``MIN_AGREEMENT`` of their hashes
   (:func:`~bptdata.nearcheck.agreements`), or whose proportions differ too much, is dropped;
   the others get :func:`~bptdata.nearcheck.similarity` (all in one
   :func:`~bptdata.nearcheck.similarities` call), and those reaching ``match`` are edges
   (a cluster part only ever matches another mesh's whole part: two scenes that share a prop
   are not copies of each other).
3. Union-find over the edges; each group's representative is its member with the smallest key.
   In ``reject`` mode a member is dropped when an edge joins it to a member kept before it in
   key order (so the assets of a kit scene stay, and the scene goes).

The result depends on the signatures and keys alone, never on their order, a worker count or
an engine: every tie is broken by key.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .nearcheck import ASPECT_SLACK, MAX_STRETCH, agreements, similarities
from .neardup import HASHES, MATCH, Signature

#: LSH layout: bands of rows hashes each (BANDS * ROWS == HASHES)
BANDS, ROWS = 20, 5
#: candidates whose sketches agree in fewer than this share of their hashes (an estimate of
#: the Jaccard index of their coarse cells) skip the exact check
MIN_AGREEMENT = 0.7
#: buckets larger than this are walked as a window of this many neighbours in key order
WINDOW = 32
_MIX = np.random.default_rng(26).integers(1, 2**63, size=ROWS + 1, dtype=np.uint64) | np.uint64(1)
assert BANDS * ROWS == HASHES
#: a MinHash bin no cell fell in
EMPTY = np.uint32(2**32 - 1)


def _distinct(x: np.ndarray) -> np.ndarray:
    """The sorted distinct values of int64 codes (a sort: numpy's hashed unique is slower)."""
    x = np.sort(x)
    return x[np.concatenate([[True], x[1:] != x[:-1]])] if len(x) else x


def band_keys(sk: np.ndarray) -> np.ndarray:
    """(S, BANDS) uint64 bucket keys of sketches (S, BANDS * ROWS), each band's index mixed in."""
    rows = sk.reshape(len(sk), BANDS, ROWS).astype(np.uint64)
    band = np.arange(BANDS, dtype=np.uint64)
    with np.errstate(over="ignore"):
        return (rows * _MIX[:ROWS]).sum(axis=2, dtype=np.uint64) + band * _MIX[ROWS]


def candidate_pairs(
    keys: np.ndarray, ids: np.ndarray, window: int = WINDOW, near: np.ndarray | None = None
) -> np.ndarray:
    """(M, 2) int64 unique pairs ``i < j`` of ids that share a bucket key.

    ``keys`` (E,) uint64 and ``ids`` (E,) int64: one entry per (part, key). ``near`` (E,) or
    (E, m), optional: the order inside a bucket, most significant column first (an entry's
    keys in other bands, so that a large bucket's window pairs entries that agree beyond this
    band); then ids break ties, so the pairs depend on the entries alone.
    """
    if near is None:
        order = np.lexsort((ids, keys))
    else:
        near = near.reshape(len(keys), -1)
        order = np.lexsort((ids, *near.T[::-1], keys))
    k, who = keys[order], ids[order]
    n = int(ids.max()) + 1 if len(ids) else 0
    found = []
    for d in range(1, min(window, len(k))):
        same = np.nonzero(k[d:] == k[:-d])[0]
        if len(same) == 0:
            break  # no bucket holds d + 1 entries
        i, j = who[same], who[same + d]
        found.append(np.minimum(i, j) * n + np.maximum(i, j))
    if not found:
        return np.zeros((0, 2), dtype=np.int64)
    code = _distinct(np.concatenate(found))
    code = code[code // n != code % n]
    return np.stack([code // n, code % n], axis=1)


@dataclass(slots=True)
class Groups:
    """Near-duplicate groups over ``n`` meshes (indices into the input lists).

    Attributes
    ----------
    group : (n,) int64
        The representative (smallest key) of each mesh's group; itself when alone.
    match : (n,) int64
        In reject mode, the kept mesh a dropped mesh duplicates; -1 for kept meshes.
    score : (n,) float32
        The similarity of that match (NaN for kept meshes).
    edges : list of (i, j, similarity)
        Every verified pair, ``i < j`` in key order.
    candidates : int
        Pairs of meshes that reached the exact check.
    """

    group: np.ndarray
    match: np.ndarray
    score: np.ndarray
    edges: list
    candidates: int


class _UnionFind:
    def __init__(self, n: int):
        self.parent = np.arange(n)

    def find(self, i: int) -> int:
        p = self.parent
        root = i
        while p[root] != root:
            root = p[root]
        while p[i] != root:
            p[i], i = root, p[i]
        return root

    def union(self, i: int, j: int) -> None:
        a, b = self.find(i), self.find(j)
        if a != b:  # the smaller index (the smaller key) stays the root
            self.parent[max(a, b)] = min(a, b)


def find_groups(
    signatures: list[Signature | None],
    keys: list,
    *,
    reject: bool = True,
    match: float = MATCH,
) -> Groups:
    """Group near-duplicate meshes.

    Parameters
    ----------
    signatures : list of N Signature or None
        One per mesh (None: never grouped, e.g. no surface).
    keys : list of N sortable
        The order representatives are chosen in (``(root, source)``: discovery order).
    reject : bool
        Also decide which members to drop (see the module docstring).
    match : float
        The similarity that makes two meshes near-duplicates.
    """
    n = len(signatures)
    rank = sorted(range(n), key=lambda i: keys[i])  # position -> mesh; everything below in ranks
    owner, part, sks = [], [], []  # per part
    for pos, i in enumerate(rank):
        sig = signatures[i]
        if sig is None:
            continue
        for p, sketch in enumerate(sig.sketches):
            sks.append(sketch)
            owner.append(pos)
            part.append(p)
    group = np.arange(n)
    matched = np.full(n, -1, dtype=np.int64)
    score = np.full(n, np.nan, dtype=np.float32)
    if not owner:
        return Groups(group, matched, score, [], 0)
    owner, part = np.array(owner), np.array(part)
    sk = np.concatenate(sks)  # (E, BANDS * ROWS): one entry per (part, frame)
    of = np.repeat(np.arange(len(sks)), [len(x) for x in sks])  # entry -> part
    keys = band_keys(sk)
    # inside a band's bucket: by the next two bands' keys, then by the whole sketch
    with np.errstate(over="ignore"):
        whole = keys.sum(axis=1, dtype=np.uint64) * _MIX[0]
    near = np.stack(
        [np.roll(keys, -1, axis=1), np.roll(keys, -2, axis=1), np.repeat(whole[:, None], BANDS, 1)],
        axis=2,
    )  # (E, BANDS, 3)
    # a band of empty bins (a small part leaves most bins empty) says nothing: no bucket
    told = ~(sk.reshape(len(sk), BANDS, ROWS) == EMPTY).all(axis=2).ravel()
    entry = np.repeat(np.arange(len(sk)), BANDS)
    pairs = candidate_pairs(keys.ravel()[told], entry[told], near=near.reshape(-1, 3)[told])
    a, b = of[pairs[:, 0]], of[pairs[:, 1]]
    ok = (owner[a] != owner[b]) & ((part[a] == 0) | (part[b] == 0))
    pairs, a, b = pairs[ok], a[ok], b[ok]
    ok = agreements(sk, pairs) / HASHES >= MIN_AGREEMENT
    a, b = a[ok], b[ok]
    # the check rules out parts whose proportions differ by more than MAX_STRETCH under every
    # permutation: the sorted extents tell without trying them
    aspects = np.concatenate(
        [signatures[rank[o]].aspect[p : p + 1] for o, p in zip(owner, part)]
    )  # (parts, 3)
    srt = np.maximum(np.sort(aspects, axis=1).astype(np.float64), 1e-3)
    log = np.log(srt)
    ratio = np.abs(log[a] - log[b]) <= np.log(MAX_STRETCH)
    fits = (ratio | (np.abs(srt[a] - srt[b]) <= ASPECT_SLACK)).all(axis=1)
    code = _distinct(np.minimum(a, b)[fits] * len(sks) + np.maximum(a, b)[fits])
    part_pairs = np.stack([code // len(sks), code % len(sks)], axis=1)
    vox = [signatures[rank[o]].voxels[p] for o, p in zip(owner, part)]
    sim = similarities(vox, aspects, part_pairs)
    best: dict[tuple[int, int], float] = {}
    for (x, y), s in zip(part_pairs.tolist(), sim.tolist()):
        ox, oy = int(owner[x]), int(owner[y])
        k = (min(ox, oy), max(ox, oy))
        best[k] = max(best.get(k, 0.0), s)
    edges = sorted((x, y, s) for (x, y), s in best.items() if s >= match)
    uf = _UnionFind(n)
    for x, y, _ in edges:
        uf.union(x, y)
    for pos in range(n):
        group[rank[pos]] = rank[uf.find(pos)]
    if reject:
        kept = np.ones(n, dtype=bool)
        links: dict[int, list] = {}
        for x, y, s in edges:
            links.setdefault(y, []).append((x, s))
        for pos in range(n):  # in key order: every earlier member is decided
            for x, s in sorted(links.get(pos, []), key=lambda e: (-e[1], e[0])):
                if kept[x]:
                    kept[pos] = False
                    matched[rank[pos]], score[rank[pos]] = rank[x], s
                    break
    out = [(rank[x], rank[y], s) for x, y, s in edges]
    return Groups(group, matched, score, out, len(best))
