"""The edges and connected parts of a triangle list: the graph primitives bptdata.metrics and
bptdata.quality share (here so that neither imports the other back)."""

from __future__ import annotations

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components


def unique_edges(faces: np.ndarray, num_vertices: int) -> tuple[np.ndarray, np.ndarray]:
    """Undirected edges of ``faces`` and how many faces share each.

    Parameters
    ----------
    faces : (F, 3) int
    num_vertices : int

    Returns
    -------
    edges : (E, 2) int64, ``edges[:, 0] < edges[:, 1]``
    counts : (E,) int64
    """
    f = np.asarray(faces).reshape(-1, 3)
    a = f.reshape(-1)  # corner j of each face and the next one: edges (0, 1), (1, 2), (2, 0)
    b = f[:, [1, 2, 0]].reshape(-1)
    key = np.minimum(a, b).astype(np.int64) * num_vertices + np.maximum(a, b)
    key.sort()  # the unique keys and their run lengths, as np.unique finds them
    starts = np.flatnonzero(np.concatenate(([True], key[1:] != key[:-1])))
    ukey = key[starts]
    counts = np.diff(np.append(starts, len(key)))
    return np.stack([ukey // num_vertices, ukey % num_vertices], axis=1), counts


def component_roots(edges: np.ndarray, num_vertices: int) -> np.ndarray:
    """Each vertex's part (V,) int64, named by the part's smallest vertex index.

    Min-label hooking with pointer jumping, vectorized: each round every root joins the smallest
    root it shares an edge with, so the number of roots at least halves per round; far cheaper
    than building a sparse matrix for the small meshes that dominate asset sets.
    """
    e = np.asarray(edges, dtype=np.int64).reshape(-1, 2)
    a, b = e[:, 0], e[:, 1]
    p = np.arange(num_vertices)
    for _ in range(128):
        pa, pb = p[a], p[b]
        diff = pa != pb
        if not diff.any():
            return p
        pa, pb = pa[diff], pb[diff]
        np.minimum.at(p, np.maximum(pa, pb), np.minimum(pa, pb))
        while True:  # compress every path to its root
            pp = p[p]
            if (pp == p).all():
                break
            p = pp
    graph = coo_matrix((np.ones(len(e), np.int8), (a, b)), shape=(num_vertices, num_vertices))
    labels = connected_components(graph, directed=False)[1]  # not reached in practice
    first = np.full(labels.max() + 1, num_vertices)
    np.minimum.at(first, labels, np.arange(num_vertices))
    return first[labels]


def count_components(edges: np.ndarray, num_vertices: int) -> int:
    """Connected parts of the vertex graph given by ``edges`` (E, 2)."""
    if num_vertices == 0:
        return 0
    p = component_roots(edges, num_vertices)
    return int((p == np.arange(num_vertices)).sum())


def interior_pairs(faces: np.ndarray, num_vertices: int):
    """Face pairs across each edge shared by exactly two faces.

    Returns
    -------
    f1, f2 : (P,) int64
        The two faces of each such edge (f1 holds the smaller half-edge index).
    j1, j2 : (P,) int64
        The corner of f1 / f2 where the shared edge starts (edge ``j -> j + 1``).
    """
    f = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    a = f.reshape(-1)
    b = f[:, [1, 2, 0]].reshape(-1)
    key = np.minimum(a, b) * num_vertices + np.maximum(a, b)
    order = np.argsort(key, kind="stable")
    k = key[order]
    n = len(k)
    same = k[1:] == k[:-1]
    # a pair: k[i] == k[i+1], and neither k[i-1] nor k[i+2] equals it (exactly two faces)
    start = np.zeros(n, dtype=bool)
    start[:-1] = same
    if n > 1:
        start[1:-1] &= ~same[:-1]
        start[:-2] &= ~same[1:]
    i = np.flatnonzero(start)
    h1, h2 = order[i], order[i + 1]
    return h1 // 3, h2 // 3, h1 % 3, h2 % 3
