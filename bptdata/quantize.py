"""Normalize, quantize and order a triangle mesh exactly as the BPT reference does.

``preprocess`` is a pure function over arrays: it reproduces, step for step, the released
``load_process_mesh`` (DESIGN.md section 2) so that its output tokenizes to the very stream the
released checkpoint was trained on.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .constants import EXTENT_EPS, NORMALIZE_SCALE, QUANT_BITS, SORT_CELL

#: below this many vertices a face's sorted triple packs into one int64 sort key (nv**3 < 2**63)
_ONE_KEY_MAX_VERTICES = 1 << 21


@dataclass(frozen=True)
class Quantized:
    """A quantized mesh in the reference's vertex and face order.

    Attributes
    ----------
    vertices : (V, 3) int16
        Quantized coordinates in ``[0, 2**bits)``, the file's axis order (x, y, z).
    faces : (F, 3) int32
        Vertex indices; each face starts at its smallest index, faces sorted.
    collapsed : int
        Faces of the input that quantization made degenerate (dropped).
    """

    vertices: np.ndarray
    faces: np.ndarray
    collapsed: int


def normalize(vertices: np.ndarray) -> np.ndarray:
    """Centre the bounding box at 0 and scale its largest extent to ``2 * 0.95``.

    Parameters
    ----------
    vertices : (V, 3) float
        Coordinates in any axis order.

    Returns
    -------
    (V, 3) float64, within ``[-0.95, 0.95]``.
    """
    v = np.asarray(vertices, dtype=np.float64)
    lo = v.min(axis=0)
    hi = v.max(axis=0)
    v = v - (lo + hi) / 2.0
    scale = 2.0 * NORMALIZE_SCALE / ((hi - lo).max() + EXTENT_EPS)
    return v * scale


def discretize(coords: np.ndarray, bits: int = QUANT_BITS) -> np.ndarray:
    """Map coordinates in ``[-1, 1]`` to integers in ``[0, 2**bits)``.

    ``q = clip(round((c + 1) / 2 * n - 0.5), 0, n - 1)`` with ``n = 2**bits``
    (round half to even, as numpy does).
    """
    n = 1 << bits
    q = np.round((np.asarray(coords, dtype=np.float64) + 1.0) / 2.0 * n - 0.5)
    return np.clip(q, 0, n - 1).astype(np.int16)


def dequantize(q: np.ndarray, bits: int = QUANT_BITS) -> np.ndarray:
    """Inverse of :func:`discretize`: cell centres in ``[-1, 1]`` as float32."""
    n = 1 << bits
    return ((np.asarray(q, dtype=np.float32) + 0.5) / n * 2.0 - 1.0).astype(np.float32)


def preprocess(
    vertices: np.ndarray,
    faces: np.ndarray,
    bits: int = QUANT_BITS,
    drop_duplicate_faces: bool = False,
) -> Quantized:
    """The reference preprocessing of DESIGN.md section 2, as a pure function.

    Parameters
    ----------
    vertices : (V, 3) float
        Coordinates in the file's axis order (x, y, z); must be finite.
    faces : (F, 3) int
        Triangle vertex indices into ``vertices``; must be in range.
    bits : int
        Quantization bits (7 in the reference).
    drop_duplicate_faces : bool
        Also drop faces that repeat another face's vertex set after quantization
        (the reference keeps them; bptdata's ``default`` pipeline drops them).

    Returns
    -------
    Quantized
        Vertices (x, y, z) and faces in the reference order.
    """
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    n_in = len(f)
    if len(v) == 0 or n_in == 0:
        return Quantized(np.zeros((0, 3), np.int16), np.zeros((0, 3), np.int32), n_in)

    # 1-3. reorder axes to (z, x, y), normalize, quantize
    q = discretize(normalize(v[:, [2, 0, 1]]), bits)

    # 4. merge equal quantized vertices; encode a row as one integer so unique is 1-D
    n = 1 << bits
    key = (q[:, 0].astype(np.int64) * n + q[:, 1]) * n + q[:, 2]
    ukey, inverse = np.unique(key, return_inverse=True)
    a = ukey // (n * n)
    b = (ukey // n) % n
    c = ukey % n

    # 5. sort by (coarse block, c, b, a) in the reordered coordinates (a, b, c)
    cells = n // SORT_CELL
    block = (c // SORT_CELL) * cells * cells + (b // SORT_CELL) * cells + (a // SORT_CELL)
    # one int64 key per (unique) vertex sorts like lexsort((a, b, c, block)), many times faster
    order = np.argsort(((block * n + c) * n + b) * n + a)
    rank = np.empty_like(order)
    rank[order] = np.arange(len(order))
    f = rank[inverse.reshape(-1)[f.reshape(-1)]].reshape(-1, 3)
    qv = np.stack([a, b, c], axis=1)[order]

    # 6. drop faces that repeat a vertex, rotate smallest index first, stable sort
    keep = (f[:, 0] != f[:, 1]) & (f[:, 1] != f[:, 2]) & (f[:, 0] != f[:, 2])
    f = f[keep]
    collapsed = n_in - len(f)
    first = np.argmin(f, axis=1)
    f = np.where(
        (first == 1)[:, None], f[:, [1, 2, 0]], np.where((first == 2)[:, None], f[:, [2, 0, 1]], f)
    )
    # sorted triple of a face whose smallest index comes first
    s = np.stack([f[:, 0], np.minimum(f[:, 1], f[:, 2]), np.maximum(f[:, 1], f[:, 2])], axis=1)
    nv = len(qv)
    if nv < _ONE_KEY_MAX_VERTICES:  # the triple fits one int64 key: stable argsort == lexsort
        order = np.argsort((s[:, 0] * nv + s[:, 1]) * nv + s[:, 2], kind="stable")
    else:
        order = np.lexsort((s[:, 2], s[:, 1], s[:, 0]))
    f = f[order]
    if drop_duplicate_faces and len(f):
        s = s[order]
        dup = np.zeros(len(f), dtype=bool)
        dup[1:] = (s[1:] == s[:-1]).all(axis=1)
        f = f[~dup]

    # 7. drop unreferenced vertices, keep order
    used = np.zeros(len(qv), dtype=bool)
    used[f.reshape(-1)] = True
    remap = np.cumsum(used) - 1
    f = remap[f]
    qv = qv[used]

    # 8. back to the file's axis order: (z, x, y) -> (x, y, z)
    qv = qv[:, [1, 2, 0]]
    return Quantized(
        np.ascontiguousarray(qv, dtype=np.int16),
        np.ascontiguousarray(f, dtype=np.int32),
        collapsed,
    )
