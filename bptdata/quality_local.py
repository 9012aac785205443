"""Local quality measures: how regular each vertex's edges are, and what repeats exactly.

A modeller copies pieces (the same part placed twice, mirrored halves, the segments of a
cylinder), so exact edge vectors and whole parts repeat; around a vertex of a box-modelled or
subdivided shape the edges come in a few planned lengths. A quadric decimator leaves every
vertex with edges of unrelated lengths and nothing repeated but by chance; an isotropic
remesher leaves near-equilateral triangles. Numpy only; the measures are in
:data:`LOCAL_NAMES`.
"""

from __future__ import annotations

import math

import numpy as np

from .meshgraph import component_roots, unique_edges

#: the measures :func:`local_measures` returns
LOCAL_NAMES = [
    "local_edge_cv",
    "equilateral_share",
    "edge_repeat_share",
    "twin_part_share",
]
#: a triangle is equilateral when every corner's cosine is within this of 0.5 (about 10 deg)
EQUILATERAL_TOL = 0.174
#: parts with fewer faces than this are not compared (twin_part_share)
PART_MIN_FACES = 4


def local_measures(vertices: np.ndarray, faces: np.ndarray) -> dict:
    """:data:`LOCAL_NAMES` for one quantized mesh.

    Parameters
    ----------
    vertices : (V, 3) int
        Quantized vertices, every one referenced.
    faces : (F, 3) int

    Returns
    -------
    dict
        ``local_edge_cv``: the median over vertices of their edges' length std / mean.
        ``equilateral_share``: faces with every corner near 60 degrees. ``edge_repeat_share``: edges at least the median
        length whose exact vector (up to sign and axis order) another such edge has.
        ``twin_part_share``: faces in parts that another part matches (faces, sorted extents,
        area).
    """
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    nv = len(v)
    if len(f) == 0 or nv == 0:
        return dict.fromkeys(LOCAL_NAMES, math.nan)
    out: dict = {}
    edges, _ = unique_edges(f, nv)
    p = v[f]
    n = np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0])
    e = p[:, [1, 2, 0]] - p  # edge j runs from corner j to j + 1
    ln = np.sqrt((e * e).sum(axis=2))
    with np.errstate(invalid="ignore", divide="ignore"):
        cos = -(e * e[:, [2, 0, 1]]).sum(axis=2) / (ln * ln[:, [2, 0, 1]])  # of each corner
    c = cos[np.isfinite(cos).all(axis=1)]
    out["equilateral_share"] = (
        float((np.abs(c - 0.5) < EQUILATERAL_TOL).all(axis=1).mean()) if len(c) else math.nan
    )
    # each vertex's edges: the spread of their lengths
    dv = v[edges[:, 0]] - v[edges[:, 1]]
    el = np.sqrt((dv * dv).sum(axis=1))
    ends, w = edges.reshape(-1), np.repeat(el, 2)
    k = np.bincount(ends, minlength=nv)
    s1, s2 = np.bincount(ends, w, minlength=nv), np.bincount(ends, w * w, minlength=nv)
    ok = (k >= 3) & (s1 > 0)
    mean = s1[ok] / k[ok]
    spread = np.sqrt(np.maximum(s2[ok] / k[ok] - mean * mean, 0.0)) / mean
    out["local_edge_cv"] = float(np.median(spread)) if ok.any() else math.nan
    # exact edge vectors, up to sign and axis order (integers below 2**16 each)
    key = np.sort(np.abs(dv), axis=1).astype(np.int64)
    key = (key[:, 0] << 32) | (key[:, 1] << 16) | key[:, 2]
    long = el >= np.median(el)
    if long.sum() > 4:
        _, inv, cts = np.unique(key[long], return_inverse=True, return_counts=True)
        out["edge_repeat_share"] = float((cts[inv.reshape(-1)] >= 2).mean())
    else:
        out["edge_repeat_share"] = math.nan
    out["twin_part_share"] = _twin_parts(v, f, edges, np.sqrt((n * n).sum(axis=1)))
    return out


def _twin_parts(v: np.ndarray, f: np.ndarray, edges: np.ndarray, area2: np.ndarray) -> float:
    """Share of faces (in parts of at least PART_MIN_FACES) in a part another part matches."""
    _, part = np.unique(component_roots(edges, len(v)), return_inverse=True)
    parts = int(part.max()) + 1
    face_part = part[f[:, 0]]
    nf = np.bincount(face_part, minlength=parts)
    big = nf >= PART_MIN_FACES
    if not big.any():
        return 0.0
    lo = np.full((parts, 3), np.inf)
    hi = np.full((parts, 3), -np.inf)
    np.minimum.at(lo, part, v)
    np.maximum.at(hi, part, v)
    area = np.round(np.bincount(face_part, area2, minlength=parts))
    sig = np.concatenate([nf[:, None], np.sort(hi - lo, axis=1), area[:, None]], axis=1)[big]
    _, inv, cts = np.unique(sig, axis=0, return_inverse=True, return_counts=True)
    twin = cts[inv.reshape(-1)] >= 2
    return float(nf[big][twin].sum() / nf[big].sum())
