"""The exact check between near-duplicate candidates, and the cheap filter before it.

:func:`similarity` scores two parts' cells (:attr:`~bptdata.neardup.Signature.voxels`) under
the best signed axis permutation, each axis also slid or scaled onto the other where the slice
counts say the box's ends moved; :func:`similarities` scores a search's candidates in one call
and :func:`agreements` counts the hashes two sketches share. The C fast path
(bptdata/_neardup.c) gives the same numbers bit for bit; the functions here are the reference.
"""

from __future__ import annotations

import numpy as np

from .neardup import FLIPS, ORDERS, PERM_TABLE, PERMS, VOXELS, _neardup, coords

#: the most an axis may be longer or shorter, relative to its part's largest, than the axis it
#: is compared with (a part added or removed changes the proportions a little)
MAX_STRETCH = 1.35
#: ... unless the two differ by at most this share of their part's longest extent: about two
#: steps of a 7-bit grid, so a thin mesh that a re-export's noise thickens by a step or two
#: still compares
ASPECT_SLACK = 0.02
#: the scales the exact check tries on an axis (about either end) when the slice counts say
#: the box's ends moved: a part added or removed at the edge, a decimated rim
ALIGN_SCALES = (0.9, 0.95, 1.05, 1.1)
#: ... tried only where the permutation's plain F-score reaches this (most candidates are far
#: from a match, and an alignment lifts a copy from about 0.85)
ALIGN_FROM = 0.6


def _align_tables() -> np.ndarray:
    """(O, VOXELS) int64: where each alignment sends a cell coordinate; 0 is the identity,
    the others scale by ``ALIGN_SCALES`` about one end of the axis or the other."""
    c = np.arange(VOXELS) + 0.5
    rows = [np.arange(VOXELS)]
    for r in ALIGN_SCALES:
        for d in (0.0, VOXELS * (1 - r)):
            rows.append(np.clip(np.floor(c * r + d), 0, VOXELS - 1).astype(np.int64))
    return np.stack(rows)


_ALIGN = _align_tables()


def _grid(xyz: np.ndarray) -> np.ndarray:
    g = np.zeros((VOXELS,) * 3, dtype=bool)
    g[xyz[:, 0], xyz[:, 1], xyz[:, 2]] = True
    return g


def _dilate(g: np.ndarray) -> np.ndarray:
    """The cells within one step (26-neighbourhood) of an occupied cell."""
    out = g.copy()
    for axis in range(3):
        grown = out.copy()
        lo = [slice(None)] * 3
        hi = [slice(None)] * 3
        lo[axis], hi[axis] = slice(1, None), slice(None, -1)
        grown[tuple(lo)] |= out[tuple(hi)]
        grown[tuple(hi)] |= out[tuple(lo)]
        out = grown
    return out


def _apply(xyz: np.ndarray, k: int) -> np.ndarray:
    """Cells (K, 3) under signed permutation ``k``: new axis j is old axis ``order[j]``."""
    out = xyz[:, ORDERS[k]]
    return np.where(FLIPS[k], VOXELS - 1 - out, out)


def similarity(
    a: np.ndarray,
    b: np.ndarray,
    aspect_a: np.ndarray | None = None,
    aspect_b: np.ndarray | None = None,
    shortlist: int = 4,
) -> float:
    """How well two parts' cells agree under the best signed axis permutation: 0..1.

    The F-score of the cells found within one cell of the other part's cells. Permutations
    that put an axis of one part against an axis of the other more than ``MAX_STRETCH``
    times longer or shorter (relative to each part's largest, and by more than
    ``ASPECT_SLACK``) are ruled out; the others are ranked by how well the parts' slice
    counts along each axis agree (cheap, in integers), and only the best ``shortlist`` are
    scored, each also with b's axes mapped by the alignment (:data:`ALIGN_SCALES`) whose
    slice counts fit a's best. Near symmetric (the alignment maps b onto a).

    Parameters
    ----------
    a, b : (K,) uint16
        :attr:`~bptdata.neardup.Signature.voxels` entries (distinct cells).
    aspect_a, aspect_b : (3,) float, optional
        The parts' :attr:`Signature.aspect` rows (omitted: any proportions).
    """
    if len(a) == 0 or len(b) == 0:
        return 0.0
    axyz, bxyz = coords(a), coords(b)
    am = np.stack([np.bincount(axyz[:, k], minlength=VOXELS) for k in range(3)])
    bm = np.stack([np.bincount(bxyz[:, k], minlength=VOXELS) for k in range(3)])
    pm = np.where(FLIPS[..., None], bm[:, ::-1][ORDERS], bm[ORDERS])  # (48, 3, VOXELS)
    cost = np.abs(pm * len(a) - am * len(b)).sum(axis=(1, 2))  # both shares, times |a| |b|
    allowed = np.ones(len(PERMS), dtype=bool)
    if aspect_a is not None and aspect_b is not None:
        x = np.maximum(np.asarray(aspect_a, dtype=np.float64), 1e-3)
        y = np.maximum(np.asarray(aspect_b, dtype=np.float64), 1e-3)[ORDERS]
        off = ((y / x > MAX_STRETCH) | (x / y > MAX_STRETCH)) & (
            (y - x > ASPECT_SLACK) | (x - y > ASPECT_SLACK)
        )
        allowed = ~off.any(axis=1)
    a_dil = _dilate(_grid(axyz))
    best = 0.0
    ranked = np.lexsort((np.arange(len(PERMS)), cost))
    for k in ranked[allowed[ranked]][:shortlist]:
        g = _apply(bxyz, k)
        plain = _fscore(axyz, a_dil, g)
        best = max(best, plain)
        if plain < ALIGN_FROM:
            continue
        # each axis of b also slid or scaled onto a's where that fits the slice counts
        # better (a part added or removed moves the box's ends)
        choice = []
        for j in range(3):
            mapped = np.stack([np.bincount(t[g[:, j]], minlength=VOXELS) for t in _ALIGN])
            c = np.abs(mapped * len(a) - am[j] * len(b)).sum(axis=1)
            choice.append(int(np.argmin(c)))
        if any(choice):
            g = np.stack([_ALIGN[o][g[:, j]] for j, o in enumerate(choice)], axis=1)
            best = max(best, _fscore(axyz, a_dil, g))
    return best


def _fscore(axyz: np.ndarray, a_dil: np.ndarray, g: np.ndarray) -> float:
    """The F-score of cells ``g`` (K, 3) against cells ``axyz`` (A, 3) (``a_dil``: those
    grown by a cell), each within one cell of the other."""
    tb = _grid(g)
    precision = (tb & a_dil).sum() / tb.sum()
    recall = _dilate(tb)[axyz[:, 0], axyz[:, 1], axyz[:, 2]].sum() / len(axyz)
    if precision + recall > 0:
        return float(2 * precision * recall / (precision + recall))
    return 0.0


def similarities(
    voxels: list[np.ndarray],
    aspects: np.ndarray,
    pairs: np.ndarray,
    shortlist: int = 4,
    impl: str = "auto",
) -> np.ndarray:
    """:func:`similarity` of many pairs of parts at once (the exact check of a search).

    Parameters
    ----------
    voxels : list of P (K,) uint16
        The parts' cells.
    aspects : (P, 3) float32
        The parts' proportions.
    pairs : (M, 2) int
        Indices into ``voxels``; pairs sharing their first part are cheapest side by side.
    impl : {"auto", "numpy"}

    Returns
    -------
    (M,) float64
    """
    pairs = np.ascontiguousarray(np.asarray(pairs, dtype=np.int64).reshape(-1, 2))
    if impl == "auto" and _neardup is not None:
        cells = np.ascontiguousarray(np.concatenate(voxels or [np.zeros(0)]), dtype=np.uint16)
        offsets = np.zeros(len(voxels) + 1, dtype=np.int64)
        np.cumsum([len(x) for x in voxels], out=offsets[1:])
        asp = np.ascontiguousarray(aspects, dtype=np.float32).reshape(-1, 3)
        out = _neardup.similarities(
            cells,
            offsets,
            asp,
            pairs,
            MAX_STRETCH,
            ASPECT_SLACK,
            shortlist,
            1,
            PERM_TABLE,
            _ALIGN,
            ALIGN_FROM,
        )
        return np.frombuffer(out, dtype=np.float64)
    return np.array(
        [
            similarity(voxels[x], voxels[y], aspects[x], aspects[y], shortlist)
            for x, y in pairs.tolist()
        ],
        dtype=np.float64,
    )


def agreements(sketches: np.ndarray, pairs: np.ndarray, impl: str = "auto") -> np.ndarray:
    """How many of their ``HASHES`` hashes pairs of sketches share (the LSH's cheap filter).

    Parameters
    ----------
    sketches : (S, HASHES) uint32
    pairs : (M, 2) int
        Row indices.

    Returns
    -------
    (M,) int64
    """
    pairs = np.ascontiguousarray(np.asarray(pairs, dtype=np.int64).reshape(-1, 2))
    sk = np.ascontiguousarray(sketches, dtype=np.uint32)
    if impl == "auto" and _neardup is not None:
        return np.frombuffer(_neardup.agreements(sk, pairs), dtype=np.int64)
    out = [
        (sk[pairs[k : k + 65536, 0]] == sk[pairs[k : k + 65536, 1]]).sum(axis=1)
        for k in range(0, len(pairs), 65536)
    ]
    return np.concatenate(out).astype(np.int64) if out else np.zeros(0, dtype=np.int64)
