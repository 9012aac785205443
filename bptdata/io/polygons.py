"""Polygons and triangle strips as triangles: the face layouts FBX, USD and PLY store that a
triangle mesh does not (vectorised, no Python loop per face)."""

from __future__ import annotations

import numpy as np


def fan_triangles(counts: np.ndarray, indices: np.ndarray) -> np.ndarray:
    """Triangles of polygons given as vertex counts and their concatenated vertex indices.

    Each polygon ``(a, b, c, d, ...)`` becomes the fan ``(a, b, c), (a, c, d), ...``, as trimesh
    triangulates an OBJ polygon; polygons of fewer than 3 vertices (points, lines) give none.

    Parameters
    ----------
    counts : (P,) int
        Vertices of each polygon.
    indices : (sum(counts),) int
        The polygons' vertex indices, one polygon after another.

    Returns
    -------
    (T, 3) int64
        ``T = sum(max(counts - 2, 0))`` triangles of vertex indices.

    Raises
    ------
    ValueError
        The counts do not add up to the indices, or one is negative.
    """
    counts = np.asarray(counts, dtype=np.int64).ravel()
    indices = np.asarray(indices, dtype=np.int64).ravel()
    if (counts < 0).any() or counts.sum() != len(indices):
        raise ValueError(f"polygon counts add up to {counts.sum()}, not {len(indices)} indices")
    starts = np.cumsum(counts) - counts
    tris = np.maximum(counts - 2, 0)
    first = np.repeat(starts, tris)
    # k = 1 .. n-2 within each polygon
    k = np.arange(tris.sum(), dtype=np.int64) - np.repeat(np.cumsum(tris) - tris, tris) + 1
    return indices[np.stack([first, first + k, first + k + 1], axis=1)]


def strip_triangles(strip: np.ndarray) -> np.ndarray:
    """Triangles of triangle strips, ``-1`` separating strips (PLY ``tristrips``).

    In a strip ``v0 v1 v2 v3 ...`` triangle ``i`` is ``(v_i, v_i+1, v_i+2)`` for even ``i`` and
    ``(v_i+1, v_i, v_i+2)`` for odd ``i`` (the winding alternates, so all face one way); a
    triangle with a repeated vertex (the swaps that join strips) is left out, as are strips
    of fewer than 3 vertices.

    Parameters
    ----------
    strip : (N,) int
        Vertex indices of the strips, ``-1`` (any negative) between strips.

    Returns
    -------
    (T, 3) int64
        The triangles, strip after strip.
    """
    s = np.asarray(strip, dtype=np.int64).ravel()
    if len(s) < 3:
        return np.zeros((0, 3), dtype=np.int64)
    restart = s < 0
    # the position of each index within its strip (counted from the last restart)
    idx = np.arange(len(s))
    last = np.maximum.accumulate(np.where(restart, idx, -1))
    pos = idx - last - 1
    start = np.arange(len(s) - 2)
    a, b, c = s[start], s[start + 1], s[start + 2]
    ok = (a >= 0) & (b >= 0) & (c >= 0)
    odd = (pos[start] % 2) == 1
    tri = np.stack([np.where(odd, b, a), np.where(odd, a, b), c], axis=1)
    ok &= (a != b) & (b != c) & (a != c)
    return tri[ok]
