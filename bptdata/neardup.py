"""Near-duplicate signatures of quantized meshes.

Collections hold one asset many ways: turned by 90 degrees, mirrored, re-triangulated, jittered
by a re-export, decimated to a lighter LOD, with a part added or removed, or merged into a kit
scene. A :class:`Signature` is made to survive these:

- *voxels*: the cells of a ``VOXELS``-cube (over the bounding box, each axis at least ``THIN``
  of the longest) that area-stratified surface samples fall in, so the triangulation does not
  matter; :func:`bptdata.nearcheck.similarity` compares two parts' cells under the signed axis
  permutations with a one-cell tolerance (the exact check);
- *sketches*: MinHash sketches of the cells coarsened to a ``COARSE``-cube and grown by a cell,
  one per canonical frame (axes by decreasing spread, each turned so its skew is positive;
  where two spreads or a skew are too close to call, every frame it could be), so a turned or
  mirrored copy shares a sketch with its original: :mod:`bptdata.neargroups` hashes their
  bands to find candidates;
- *parts*: a mesh whose occupied cells fall into several separate clusters (a kit scene) also
  gets one part per large cluster, normalized alone, so the scene is found from any asset in it.

Everything is deterministic (samples from a fixed low-discrepancy sequence, hashes from a fixed
seed), so the same mesh gives the same signature in any worker; the C fast path
(bptdata/_neardup.c) gives the same arrays as the numpy code here, bit for bit.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import numpy as np
from scipy import ndimage

try:  # the C fast path (bptdata/_neardup.c): the same signatures and scores bit for bit
    from . import _neardup
except ImportError:  # no compiler at install: numpy below
    _neardup = None

#: cells per axis of the grid the exact check compares (1/32 of the longest extent)
VOXELS = 32
#: surface samples per part (about 0.7 per surface cell of a cube; the check's one-cell
#: tolerance covers the gaps)
SAMPLES = 4096
#: a kit-scene cluster gets its own part when it holds at least this share of the samples
MIN_PART_SHARE = 0.05
#: at most this many cluster parts per mesh (the largest), besides the whole mesh
MAX_PARTS = 8
#: two meshes are near-duplicates when :func:`~bptdata.nearcheck.similarity` reaches this
#: (the F-score of their cells)
MATCH = 0.90
#: cells per axis of the grid the sketches are made on, and hashes per sketch
COARSE, HASHES = 16, 100
#: two spreads (or a skew and 0) closer than this leave the frame ambiguous
AMBIGUOUS = 0.15
#: each axis of the grid spans at least this share of the box's longest extent, centred on
#: the part: a thin part keeps some detail across its thickness, but its noise (a
#: re-export's jitter, a quantization step) is not stretched over the whole grid
THIN = 0.5
_SEED = 25

#: the 48 signed permutations: (axis order, flipped axes), identity first
PERMS = [
    (p, s)
    for p in itertools.permutations(range(3))
    for s in itertools.product((False, True), repeat=3)
]
ORDERS = np.array([p for p, _ in PERMS])  # (48, 3)
FLIPS = np.array([s for _, s in PERMS])  # (48, 3)


def _coarse_maps() -> np.ndarray:
    """(48, COARSE**3) int64: where each signed permutation sends each coarse cell."""
    c = np.arange(COARSE**3)
    xyz = np.stack([c // (COARSE * COARSE), (c // COARSE) % COARSE, c % COARSE], axis=1)
    t = xyz[:, ORDERS]  # (cells, 48, 3)
    t = np.where(FLIPS[None], COARSE - 1 - t, t)
    return ((t[..., 0] * COARSE + t[..., 1]) * COARSE + t[..., 2]).T


_MAPS = _coarse_maps()
_CELL_HASH = np.random.default_rng(_SEED).integers(0, 2**32, size=COARSE**3, dtype=np.uint64)
#: (48, 6) int64: each signed permutation's axis order and flips, as the C fast path takes them
PERM_TABLE = np.ascontiguousarray(np.concatenate([ORDERS, FLIPS], axis=1), dtype=np.int64)
if _neardup is not None and _neardup.grid() != (VOXELS, COARSE, HASHES):
    _neardup = None  # built for other grid sizes: numpy


@dataclass(slots=True)
class Signature:
    """What near-duplicate search keeps of one mesh, per part (part 0: the whole mesh).

    Attributes
    ----------
    voxels : list of P (K,) uint16 arrays
        Each part's occupied cells, ``x * VOXELS**2 + y * VOXELS + z``, sorted, each axis of
        its bounding box stretched over the grid.
    sketches : list of P (S, HASHES) uint32 arrays
        Each part's MinHash sketches, one per distinct canonical frame.
    aspect : (P, 3) float32
        Each part's bounding-box extents over its largest.
    """

    voxels: list[np.ndarray]
    sketches: list[np.ndarray]
    aspect: np.ndarray

    @property
    def parts(self) -> int:
        return len(self.voxels)


def _r2(n: int) -> tuple[np.ndarray, np.ndarray]:
    """The first ``n`` points of the R2 low-discrepancy sequence in the unit square."""
    g = 1.32471795724474602596  # the plastic number
    i = np.arange(1, n + 1, dtype=np.float64)
    return (0.5 + i / g) % 1.0, (0.5 + i / (g * g)) % 1.0


def surface_samples(corners: np.ndarray, count: int) -> tuple[np.ndarray, np.ndarray]:
    """``count`` area-stratified points on triangles, with their faces' unit normals.

    Point ``i`` lies on the face whose cumulative area holds ``(i + 0.5) / count`` of the
    total, at barycentric coordinates from the R2 sequence: no random draw.

    Parameters
    ----------
    corners : (F, 3, 3) float
        Triangle corners.
    count : int

    Returns
    -------
    points : (count, 3) float64
    normals : (count, 3) float64 (zero rows where every face is degenerate)
    """
    c = np.asarray(corners, dtype=np.float64)
    cross = np.cross(c[:, 1] - c[:, 0], c[:, 2] - c[:, 0])
    area = np.linalg.norm(cross, axis=1)
    cum = np.cumsum(area)
    if len(cum) == 0 or cum[-1] <= 0:
        return np.zeros((0, 3)), np.zeros((0, 3))
    at = (np.arange(count) + 0.5) / count * cum[-1]
    face = np.minimum(np.searchsorted(cum, at, side="right"), len(cum) - 1)
    u, w = _r2(count)
    fold = u + w > 1.0
    u[fold], w[fold] = 1.0 - u[fold], 1.0 - w[fold]
    o = c[face, 0]
    pts = o + u[:, None] * (c[face, 1] - o) + w[:, None] * (c[face, 2] - o)
    nrm = cross[face] / np.maximum(area[face], 1e-30)[:, None]
    return pts, nrm


def _cells(points: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """The cell index of each point (N,) in the box ``lo..hi``, each axis stretched over the
    grid (a thin part keeps detail across its thickness; :attr:`Signature.aspect` keeps the
    proportions)."""
    ext = np.maximum(hi - lo, THIN * max(float((hi - lo).max()), 1e-12))
    org = lo - (ext - (hi - lo)) * 0.5  # a thin axis centred in its longer span
    q = np.clip((points - org) / ext * VOXELS, 0, VOXELS - 1).astype(np.int64)
    return (q[:, 0] * VOXELS + q[:, 1]) * VOXELS + q[:, 2]


def _aspect(lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """(3,) float32 extents over the largest extent."""
    ext = hi - lo
    return (ext / max(float(ext.max()), 1e-12)).astype(np.float32)


def _occupied(cells: np.ndarray) -> np.ndarray:
    grid = np.zeros(VOXELS**3, dtype=bool)
    grid[cells] = True
    return grid


def _clusters(grid: np.ndarray) -> tuple[int, np.ndarray]:
    """Spatially separate clusters of occupied cells (26-connected): their count and the
    (VOXELS**3,) label of each cell (0: empty)."""
    label, n = ndimage.label(grid.reshape((VOXELS,) * 3), structure=np.ones((3, 3, 3)))
    return n, label.ravel()


def coords(cells: np.ndarray) -> np.ndarray:
    """Cell indices (K,) as (K, 3) int64 coordinates."""
    c = cells.astype(np.int64)
    return np.stack([c // (VOXELS * VOXELS), (c // VOXELS) % VOXELS, c % VOXELS], axis=1)


def frames(xyz: np.ndarray, aspect: np.ndarray) -> np.ndarray:
    """Indices into :data:`PERMS` of the canonical frames of cells (K, 3) of a part with
    proportions ``aspect`` (3,): axes by decreasing extent, each turned so its skew is
    positive; every frame where two extents or a skew are too close to call."""
    e = 2 * xyz.astype(np.int64) - (VOXELS - 1)  # twice the offset from the centre: exact
    m2, m3 = (e * e).sum(axis=0) / len(e), (e * e * e).sum(axis=0) / len(e)
    skew = m3 / (m2 * np.sqrt(m2))
    v = np.asarray(aspect, dtype=np.float64)[ORDERS] + 1e-6  # (48, 3) in each frame's order
    sk = skew[ORDERS]
    ordered = (v[:, 1] <= v[:, 0] * (1 + AMBIGUOUS)) & (v[:, 2] <= v[:, 1] * (1 + AMBIGUOUS))
    signs = np.where(FLIPS, sk < AMBIGUOUS, sk > -AMBIGUOUS).all(axis=1)
    return np.nonzero(ordered & signs)[0]


def sketches(xyz: np.ndarray, aspect: np.ndarray) -> np.ndarray:
    """(S, HASHES) uint32 MinHash sketches of cells (K, 3), one per distinct canonical frame
    (:func:`frames`).

    One hash per coarse cell, split into ``HASHES`` bins by its low digits; a bin's value is
    its smallest hash (one-permutation hashing), ``2**32 - 1`` when empty.
    """
    r = VOXELS // COARSE
    g = np.zeros((COARSE + 2,) * 3, dtype=bool)
    q = xyz // r
    for dx, dy, dz in itertools.product((0, 1, 2), repeat=3):  # grown by one coarse cell
        g[q[:, 0] + dx, q[:, 1] + dy, q[:, 2] + dz] = True
    x, y, z = np.nonzero(g[1:-1, 1:-1, 1:-1])
    coarse = (x * COARSE + y) * COARSE + z
    fr = frames(xyz, aspect)
    h = _CELL_HASH[_MAPS[fr][:, coarse]]  # (S, K)
    slot = (np.arange(len(fr))[:, None] * HASHES + (h % HASHES).astype(np.int64)).ravel()
    out = np.full(len(fr) * HASHES, 2**32 - 1, dtype=np.uint64)
    np.minimum.at(out, slot, (h // HASHES).ravel() & 0xFFFFFFFF)
    return np.unique(out.reshape(len(fr), HASHES).astype(np.uint32), axis=0)


def _part(cells: np.ndarray, aspect: np.ndarray) -> tuple:
    return cells.astype(np.uint16), sketches(coords(cells), aspect), aspect


def signature(vertices: np.ndarray, faces: np.ndarray, impl: str = "auto") -> Signature | None:
    """The near-duplicate signature of a quantized mesh (None: no face has area).

    Parameters
    ----------
    vertices : (V, 3) int
        Quantized coordinates (any bits: only their ratios matter).
    faces : (F, 3) int
    impl : {"auto", "numpy"}
        ``"auto"``: the C fast path where it is built (the same arrays), else numpy.
    """
    v = np.ascontiguousarray(np.asarray(vertices, dtype=np.float64).reshape(-1, 3))
    f = np.ascontiguousarray(np.asarray(faces, dtype=np.int64).reshape(-1, 3))
    if len(f) == 0 or len(v) == 0:
        return None
    if impl == "auto" and _neardup is not None:
        parts = _neardup.signature(
            v, f, SAMPLES, MIN_PART_SHARE, MAX_PARTS, _CELL_HASH, PERM_TABLE, AMBIGUOUS, THIN
        )
        if parts is None:
            return None
        return Signature(
            [np.frombuffer(c, dtype=np.uint16) for c, _, _ in parts],
            [np.frombuffer(k, dtype=np.uint32).reshape(-1, HASHES) for _, k, _ in parts],
            np.stack([np.frombuffer(a, dtype=np.float32) for _, _, a in parts]),
        )
    return signature_numpy(v, f)


def signature_numpy(v: np.ndarray, f: np.ndarray) -> Signature | None:
    """:func:`signature` in numpy (the reference the C fast path is tested against)."""
    corners = v[f]
    pts, _ = surface_samples(corners, SAMPLES)
    if len(pts) == 0:
        return None
    lo, hi = v.min(axis=0), v.max(axis=0)
    grid = _occupied(_cells(pts, lo, hi))
    parts = [_part(np.flatnonzero(grid), _aspect(lo, hi))]
    n, label = _clusters(grid)
    if n > 1:  # a kit scene: each large cluster also alone, in its own frame
        share = np.bincount(label[_cells(pts, lo, hi)], minlength=n + 1)[1:] / len(pts)
        big = [
            c for c in np.argsort(-share, kind="stable")[:MAX_PARTS] if share[c] >= MIN_PART_SHARE
        ]
        if len(big) > 1:
            face_label = label[_cells(corners.mean(axis=1), lo, hi)]
            for c in sorted(big):
                part = corners[face_label == c + 1]
                p, _ = surface_samples(part, SAMPLES)
                if len(p) == 0:  # no face of area has its centre in the cluster's cells
                    continue
                flat = part.reshape(-1, 3)
                plo, phi = flat.min(axis=0), flat.max(axis=0)
                cells = np.flatnonzero(_occupied(_cells(p, plo, phi)))
                parts.append(_part(cells, _aspect(plo, phi)))
    voxels, sk, aspect = zip(*parts)
    return Signature(list(voxels), list(sk), np.stack(aspect))
