"""Quality measures of a mesh's topology and parts: quads after re-pairing, poles, per-part spreads.

A modeller builds in quads and in parts; exported as triangles, each quad is two faces whose
shared edge (the diagonal) is the longest edge of both, and the vertices of a quad mesh have
four quad edges away from its poles. Organic low-poly models keep that even where the quads are
not planar (an animal, a bush), which bptdata.quality's coplanar measures cannot see. A quadric
decimator or remesher leaves triangles whose longest edges rarely meet, and one shell whose
faces and edges spread alike everywhere. Numpy only (cheap next to loading a file); the
measures are in :data:`TOPOLOGY_NAMES`.
"""

from __future__ import annotations

import math

import numpy as np

from .meshgraph import component_roots, interior_pairs, unique_edges

#: the measures :func:`topology_measures` returns
TOPOLOGY_NAMES = [
    "quad_match_share",
    "quad_regular_share",
    "pole_share",
    "part_area_cv",
    "part_edge_cv",
    "log_closed_parts",
]
#: parts with fewer faces than this do not count in the per-part spreads
PART_MIN_FACES = 4


def longest_edges(v: np.ndarray, f: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Each face's longest edge (F,) (edge ``j`` runs from corner ``j`` to ``j + 1``) and
    whether it is strictly the longest (F,) bool; squared lengths, exact on the integer grid."""
    p = v[f]
    e = p[:, [1, 2, 0]] - p
    l2 = (e * e).sum(axis=2)
    j = l2.argmax(axis=1)
    top = np.sort(l2, axis=1)
    return j, top[:, 2] > top[:, 1]


def quad_pairs(v: np.ndarray, f: np.ndarray, f1, f2, j1, j2) -> np.ndarray:
    """The interior edges (of :func:`bptdata.meshgraph.interior_pairs`) that are the strict
    longest edge of both their faces: the diagonals of the quads a modeller triangulated (P,)."""
    j, strict = longest_edges(v, f)
    return strict[f1] & strict[f2] & (j[f1] == j1) & (j[f2] == j2)


def _part_cv(label: np.ndarray, x: np.ndarray, weight: np.ndarray, parts: int) -> float:
    """The mean over parts, weighted by ``weight`` (per part), of std / mean of ``x`` within
    each part; parts of weight 0 do not count."""
    n = np.bincount(label, minlength=parts).astype(np.float64)
    s1 = np.bincount(label, x, minlength=parts)
    s2 = np.bincount(label, x * x, minlength=parts)
    ok = (weight > 0) & (s1 > 0)
    if not ok.any():
        return math.nan
    mean = s1[ok] / n[ok]
    var = np.maximum(s2[ok] / n[ok] - mean * mean, 0.0)
    return float((np.sqrt(var) / mean * weight[ok]).sum() / weight[ok].sum())


def topology_measures(vertices: np.ndarray, faces: np.ndarray, pairs=None) -> dict:
    """:data:`TOPOLOGY_NAMES` for one quantized mesh.

    Parameters
    ----------
    vertices : (V, 3) int
        Quantized vertices, every one referenced.
    faces : (F, 3) int
    pairs : tuple, optional
        ``interior_pairs(faces, V)`` when the caller has it.

    Returns
    -------
    dict
        ``quad_match_share``: faces in a quad pair (:func:`quad_pairs`). ``quad_regular_share``
        and ``pole_share``: interior vertices with 4, and with 3 or 5, edges once the quads'
        diagonals are removed. ``part_area_cv`` and ``part_edge_cv``: the face-area and
        edge-length std / mean within each part of at least :data:`PART_MIN_FACES` faces,
        averaged weighted by faces. ``log_closed_parts``: log10(1 + parts without a boundary
        edge).
    """
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    nv, nf = len(v), len(f)
    if nf == 0 or nv == 0:
        return dict.fromkeys(TOPOLOGY_NAMES, math.nan)
    f1, f2, j1, j2 = pairs if pairs is not None else interior_pairs(f, nv)
    diag = quad_pairs(v, f, f1, f2, j1, j2)
    edges, counts = unique_edges(f, nv)
    val = np.bincount(edges.reshape(-1), minlength=nv)
    ends = np.concatenate([f[f1[diag], j1[diag]], f[f1[diag], (j1[diag] + 1) % 3]])
    qval = val - np.bincount(ends, minlength=nv)
    boundary = np.zeros(nv, dtype=bool)
    boundary[edges[counts != 2].reshape(-1)] = True
    inner = ~boundary
    out = {"quad_match_share": float(2 * diag.sum() / nf)}
    if inner.any():
        q = qval[inner]
        out["quad_regular_share"] = float((q == 4).mean())
        out["pole_share"] = float(((q == 3) | (q == 5)).mean())
    else:
        out["quad_regular_share"] = out["pole_share"] = math.nan
    root = component_roots(edges, nv)
    _, part = np.unique(root, return_inverse=True)
    parts = int(part.max()) + 1
    face_part = part[f[:, 0]]
    per_part = np.bincount(face_part, minlength=parts)
    weight = np.where(per_part >= PART_MIN_FACES, per_part, 0).astype(np.float64)
    p = v[f]
    n = np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0])
    out["part_area_cv"] = _part_cv(face_part, np.sqrt((n * n).sum(axis=1)), weight, parts)
    d = v[edges[:, 0]] - v[edges[:, 1]]
    out["part_edge_cv"] = _part_cv(part[edges[:, 0]], np.sqrt((d * d).sum(axis=1)), weight, parts)
    open_part = np.zeros(parts, dtype=bool)
    open_part[part[edges[counts == 1, 0]]] = True
    closed = int(((per_part >= PART_MIN_FACES) & ~open_part).sum())
    out["log_closed_parts"] = math.log10(1 + closed)
    return out
