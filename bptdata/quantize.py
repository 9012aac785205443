"""Normalize, quantize and order a triangle mesh exactly as the BPT reference does.

``preprocess`` is a pure function over arrays: it reproduces, step for step, the released
``load_process_mesh`` (docs/codec.md, "Reference preprocessing") so that its output tokenizes to the very stream the
released checkpoint was trained on.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .constants import EXTENT_EPS, NORMALIZE_SCALE, QUANT_BITS, SORT_CELL

try:  # the C fast path (bptdata/_mesh.c): the same output bit for bit, without numpy's overhead
    from . import _mesh
except ImportError:  # pragma: no cover - built without a C compiler
    _mesh = None

#: whether the C fast path of :func:`preprocess` (and of the core metrics) is built
HAVE_C = _mesh is not None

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
        Coordinates in any axis order (the result does not depend on it, column for column).

    Returns
    -------
    (V, 3) float64, within ``[-0.95, 0.95]``.
    """
    v = np.asarray(vertices, dtype=np.float64)
    lo = v.min(axis=0)
    hi = v.max(axis=0)
    v = v - (lo + hi) / 2.0
    v *= 2.0 * NORMALIZE_SCALE / ((hi - lo).max() + EXTENT_EPS)
    return v


def discretize(coords: np.ndarray, bits: int = QUANT_BITS) -> np.ndarray:
    """Map coordinates in ``[-1, 1]`` to integers in ``[0, 2**bits)``.

    ``q = clip(round((c + 1) / 2 * n - 0.5), 0, n - 1)`` with ``n = 2**bits``
    (round half to even, as numpy does).
    """
    n = 1 << bits
    q = np.asarray(coords, dtype=np.float64) + 1.0  # the same steps as above, in place
    q /= 2.0
    q *= n
    q -= 0.5
    np.round(q, out=q)
    np.clip(q, 0, n - 1, out=q)
    return q.astype(np.int16)


def dequantize(q: np.ndarray, bits: int = QUANT_BITS) -> np.ndarray:
    """Inverse of :func:`discretize`: cell centres in ``[-1, 1]`` as float32."""
    n = 1 << bits
    return ((np.asarray(q, dtype=np.float32) + 0.5) / n * 2.0 - 1.0).astype(np.float32)


def preprocess(
    vertices: np.ndarray,
    faces: np.ndarray,
    bits: int = QUANT_BITS,
    drop_duplicate_faces: bool = False,
    impl: str = "auto",
) -> Quantized:
    """The reference preprocessing (docs/codec.md), as a pure function.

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
    impl : {"auto", "c", "numpy"}
        ``auto`` runs the C fast path (:data:`HAVE_C`) where it takes the input and numpy
        otherwise; both give identical arrays (tested). ``numpy`` is the reference below.

    Returns
    -------
    Quantized
        Vertices (x, y, z) and faces in the reference order.
    """
    if impl not in ("auto", "c", "numpy"):
        raise ValueError(f"impl must be 'auto', 'c' or 'numpy', not {impl!r}")
    if impl == "c" and _mesh is None:
        raise RuntimeError(
            "the C preprocessing (bptdata._mesh) is not built; reinstall with a C compiler"
        )
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    if impl != "numpy" and _mesh is not None and v.ndim == 2 and v.shape[1] == 3:
        # None: input the C path does not take (non-finite, out-of-range, empty); numpy decides
        out = _mesh.preprocess(
            np.ascontiguousarray(v),
            np.ascontiguousarray(f),
            bits,
            SORT_CELL,
            drop_duplicate_faces,
            2.0 * NORMALIZE_SCALE,
            EXTENT_EPS,
        )
        if out is not None:
            qv = np.frombuffer(out[0], dtype=np.int16).reshape(-1, 3)
            return Quantized(qv, np.frombuffer(out[1], dtype=np.int32).reshape(-1, 3), out[2])
    if impl == "c":
        raise ValueError("the C preprocessing does not take this input (see impl='auto')")
    n_in = len(f)
    if len(v) == 0 or n_in == 0:
        return Quantized(np.zeros((0, 3), np.int16), np.zeros((0, 3), np.int32), n_in)

    # 1-3. normalize and quantize; per axis, so the reorder to (a, b, c) = (z, x, y) can wait
    q = discretize(normalize(v), bits).astype(np.int64)
    a, b, c = q[:, 2], q[:, 0], q[:, 1]

    # 4-5. merge equal quantized vertices and sort them by (coarse block, c, b, a): one int64
    # key per vertex that orders like lexsort((a, b, c, block)), so the sorted unique keys are
    # the reference's vertex order and the inverse is each input vertex's rank in it
    n = 1 << bits
    cells = n // SORT_CELL
    block = (c // SORT_CELL) * (cells * cells) + (b // SORT_CELL) * cells + a // SORT_CELL
    ukey, rank = np.unique(((block * n + c) * n + b) * n + a, return_inverse=True)
    f = rank.reshape(-1)[f]

    # 6. drop faces that repeat a vertex, rotate smallest index first, stable sort
    keep = (f[:, 0] != f[:, 1]) & (f[:, 1] != f[:, 2]) & (f[:, 0] != f[:, 2])
    f = f[keep]
    collapsed = n_in - len(f)
    first = np.argmin(f, axis=1)
    f = np.where(
        (first == 1)[:, None], f[:, [1, 2, 0]], np.where((first == 2)[:, None], f[:, [2, 0, 1]], f)
    )
    # sorted triple of a face whose smallest index comes first
    lo, hi = np.minimum(f[:, 1], f[:, 2]), np.maximum(f[:, 1], f[:, 2])
    nv = len(ukey)
    if nv < _ONE_KEY_MAX_VERTICES:  # the triple fits one int64 key: stable argsort == lexsort
        key = (f[:, 0] * nv + lo) * nv + hi
        order = np.argsort(key, kind="stable")
        f = f[order]
        if drop_duplicate_faces and len(f):
            key = key[order]
            f = f[np.concatenate(([True], key[1:] != key[:-1]))]
    else:
        order = np.lexsort((hi, lo, f[:, 0]))
        f = f[order]
        if drop_duplicate_faces and len(f):
            s = np.stack([f[:, 0], lo[order], hi[order]], axis=1)
            f = f[np.concatenate(([True], (s[1:] != s[:-1]).any(axis=1)))]

    # 7-8. drop unreferenced vertices (order kept); back to the file's axis order (x, y, z) =
    # (b, c, a), decoded from the keys
    qv = np.stack([(ukey // n) % n, (ukey // (n * n)) % n, ukey % n], axis=1)
    used = np.zeros(nv, dtype=bool)
    used[f.reshape(-1)] = True
    if not used.all():
        f = (np.cumsum(used) - 1)[f]
        qv = qv[used]
    return Quantized(qv.astype(np.int16), f.astype(np.int32), collapsed)
