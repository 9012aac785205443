"""The mesh tokenizations the BPT paper compares (its Table 1), and the locality measure AVD@t.

Every tokenizer takes a quantized mesh in the reference order of
:func:`bptdata.quantize.preprocess` (vertices (V, 3) in ``[0, 128)``, faces sorted) and returns a
:class:`Tokenization`: the token stream, its length and the sequence of vertices it emits, which
is what :func:`avd_sums` measures. Compression ratios are ``tokens / (9 x faces)``.

- ``vanilla``: nine coordinates per face (MeshXL, MeshAnything; ratio 1.0).
- ``block``: BPT's block-wise indexing without patches (paper, section 3.2, "Block indexes
  compression"): the faces' corners in face order, each as (block, offset), the block token left
  out when it equals the previous vertex's block.
- ``amt``: Adjacent Mesh Tokenization of MeshAnything V2 (Chen et al. 2024): faces are walked so
  that each next face shares the last two emitted vertices and costs one vertex; where no unvisited
  face does, a separator, and the walk restarts at the first unvisited face (three vertices).
  Tokens are counted as the BPT paper's Table 1 does: 3 coordinates per vertex + 1 per separator.
- ``bpt``: the full stream of :func:`bptdata.codec.encode`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .codec import encode
from .constants import BLOCK_SIZE, OFFSET_SIZE, Vocab

#: the tokenizers of :func:`tokenize`, in the order of the paper's Table 1 (longest first)
TOKENIZERS = ("vanilla", "block", "amt", "bpt")
#: AVD@t is reported for t = 1 .. AVD_MAX_T (the range of the paper's locality figure)
AVD_MAX_T = 64


@dataclass(frozen=True)
class Tokenization:
    """One tokenizer's output for one mesh.

    Attributes
    ----------
    name : str
        One of :data:`TOKENIZERS`.
    tokens : (T,) int32
        The token stream (ids are tokenizer-specific; see each function).
    order : (N,) int64
        Indices into the mesh's vertices, in the order the stream emits them (separators and
        block tokens left out; a vertex emitted twice appears twice).
    """

    name: str
    tokens: np.ndarray
    order: np.ndarray

    @property
    def num_tokens(self) -> int:
        return int(len(self.tokens))


def _faces(faces) -> np.ndarray:
    return np.asarray(faces, dtype=np.int64).reshape(-1, 3)


def vanilla(vertices: np.ndarray, faces: np.ndarray) -> Tokenization:
    """Nine coordinate tokens per face: ``(x1, y1, z1, x2, y2, z2, x3, y3, z3)`` in face order.

    Parameters
    ----------
    vertices : (V, 3) int
        Quantized coordinates.
    faces : (F, 3) int
        Faces in the reference order.

    Returns
    -------
    Tokenization with ``9 F`` tokens (coordinate values as ids) and ``order`` of length ``3 F``.
    """
    f = _faces(faces)
    order = f.reshape(-1)
    tokens = np.asarray(vertices, dtype=np.int32).reshape(-1, 3)[order].reshape(-1)
    return Tokenization("vanilla", tokens, order)


def block_ids(
    vertices: np.ndarray, block_size: int = BLOCK_SIZE, offset_size: int = OFFSET_SIZE
) -> tuple[np.ndarray, np.ndarray]:
    """BPT's block-wise index of each vertex (paper, Eq. 2).

    Returns
    -------
    blocks : (V,) int64
        ``(x // O) B^2 + (y // O) B + z // O`` in ``[0, B^3)``.
    offsets : (V,) int64
        ``(x % O) O^2 + (y % O) O + z % O`` in ``[0, O^3)``.
    """
    v = np.asarray(vertices, dtype=np.int64).reshape(-1, 3)
    hi = v // offset_size
    lo = v % offset_size
    blocks = (hi[:, 0] * block_size + hi[:, 1]) * block_size + hi[:, 2]
    offsets = (lo[:, 0] * offset_size + lo[:, 1]) * offset_size + lo[:, 2]
    return blocks, offsets


def block_only(
    vertices: np.ndarray,
    faces: np.ndarray,
    block_size: int = BLOCK_SIZE,
    offset_size: int = OFFSET_SIZE,
) -> Tokenization:
    """BPT's block-wise indexing alone, without patch aggregation.

    The vertex sequence is the vanilla one (each face's three corners, faces in order). Vertex
    ``i`` of it emits ``offset_start + o_i``, preceded by its block token ``b_i`` when ``i = 0``
    or ``b_i != b_{i-1}`` (paper, Eq. 3: runs of vertices in one block share one block token).
    Every face has exactly three vertices, so no separator is needed. Token ids are those of
    BPT's vocabulary (block ``[0, B^3)``, offset ``[B^3, B^3 + O^3)``).

    Returns
    -------
    Tokenization with between ``3 F + 1`` and ``6 F`` tokens.
    """
    vocab = Vocab(block_size, offset_size)
    order = _faces(faces).reshape(-1)
    blocks, offsets = block_ids(vertices, block_size, offset_size)
    b = blocks[order]
    o = offsets[order] + vocab.offset_start
    new_block = np.ones(len(order), dtype=bool)
    new_block[1:] = b[1:] != b[:-1]
    # interleave: each vertex takes 1 or 2 slots
    width = new_block.astype(np.int64) + 1
    end = np.cumsum(width)
    tokens = np.empty(int(end[-1]) if len(end) else 0, dtype=np.int32)
    tokens[end - 1] = o
    tokens[(end - 2)[new_block]] = b[new_block]
    return Tokenization("block", tokens, order)


def amt(vertices: np.ndarray, faces: np.ndarray, bits: int = 7) -> Tokenization:
    """Adjacent Mesh Tokenization (MeshAnything V2, Chen et al. 2024, section 3).

    Faces are taken with their corners sorted ascending (AMT does not keep orientation) and in
    the order of their sorted corner triples, the order :func:`bptdata.quantize.preprocess`
    gives. The walk:

    1. Start (or restart after a separator) at the first unvisited face; emit its three
       vertices ``a < b < c``.
    2. With ``(u, v)`` the last two emitted vertices, look for unvisited faces ``{u, v, w}``;
       if there are any, emit the one with the smallest ``w`` (the earliest such face when
       duplicates tie) and repeat 2.
    3. Otherwise emit a separator and go to 1. No separator follows the last face.

    This is the rule of the authors' released ``adjacent_mesh_tokenization.py`` (smallest common
    neighbour of the last two vertices that closes an unvisited face).

    Parameters
    ----------
    vertices : (V, 3) int
        Quantized coordinates in ``[0, 2**bits)``.
    faces : (F, 3) int
        Faces (any order of corners; sorted here).
    bits : int
        Coordinate bits; the separator token is ``2**bits`` (128, as in MeshAnything V2).

    Returns
    -------
    Tokenization with ``3 N + S`` tokens: the three coordinates of each of the ``N`` emitted
    vertices and ``S`` separators; ``order`` holds the ``N`` vertices.
    """
    s = np.sort(_faces(faces), axis=1)
    nf = len(s)
    if nf == 0:
        return Tokenization("amt", np.zeros(0, np.int32), np.zeros(0, np.int64))
    s = s[np.lexsort((s[:, 2], s[:, 1], s[:, 0]))]
    fl = s.tolist()
    # faces on each undirected edge (key = lo * V + hi), in face order
    nv = int(s.max()) + 1
    edges: dict[int, list[int]] = {}
    for fi, (a, b, c) in enumerate(fl):
        for lo, hi in ((a, b), (a, c), (b, c)):
            edges.setdefault(lo * nv + hi, []).append(fi)
    visited = [False] * nf
    seq: list[int] = []  # vertex indices, -1 for a separator
    nxt = 0
    left = nf
    while left:
        if not seq or seq[-1] < 0:
            while visited[nxt]:
                nxt += 1
            visited[nxt] = True
            left -= 1
            seq.extend(fl[nxt])
            continue
        u, v = seq[-2], seq[-1]
        key = u * nv + v if u < v else v * nv + u
        best = -1
        best_w = nv
        for fi in edges[key]:
            if visited[fi]:
                continue
            a, b, c = fl[fi]
            w = a if a != u and a != v else (b if b != u and b != v else c)
            if w < best_w:
                best, best_w = fi, w
        if best < 0:
            seq.append(-1)
        else:
            visited[best] = True
            left -= 1
            seq.append(best_w)
    seq_a = np.asarray(seq, dtype=np.int64)
    is_vertex = seq_a >= 0
    order = seq_a[is_vertex]
    coords = np.asarray(vertices, dtype=np.int32).reshape(-1, 3)
    width = np.where(is_vertex, 3, 1)
    end = np.cumsum(width)
    tokens = np.full(int(end[-1]), 1 << bits, dtype=np.int32)
    start = (end - width)[is_vertex]
    for k in range(3):
        tokens[start + k] = coords[order, k]
    return Tokenization("amt", tokens, order)


def bpt_points(
    tokens: np.ndarray, block_size: int = BLOCK_SIZE, offset_size: int = OFFSET_SIZE
) -> np.ndarray:
    """Quantized coordinates of the vertices a BPT stream emits, in stream order (vectorized).

    Each offset token is one vertex in the block of the last block or patch-start token before
    it (docs/codec.md, "The token stream").

    Parameters
    ----------
    tokens : (T,) int
        A well-formed BPT stream (no BOS/EOS).

    Returns
    -------
    (N, 3) int16, ``N`` the number of offset tokens.
    """
    vocab = Vocab(block_size, offset_size)
    t = np.asarray(tokens, dtype=np.int64).reshape(-1)
    is_off = (t >= vocab.offset_start) & (t < vocab.patch_start)
    block = np.where(t >= vocab.patch_start, t - vocab.patch_start, t)
    pos = np.where(~is_off, np.arange(len(t)), -1)
    last = np.maximum.accumulate(pos) if len(t) else pos
    off_pos = np.flatnonzero(is_off)
    if len(off_pos) and last[off_pos[0]] < 0:
        raise ValueError("BPT stream has an offset token before any block token")
    b = block[last[off_pos]]
    o = t[off_pos] - vocab.offset_start
    bs, os_ = block_size, offset_size
    pts = np.stack(
        [
            (b // (bs * bs)) * os_ + o // (os_ * os_),
            ((b // bs) % bs) * os_ + (o // os_) % os_,
            (b % bs) * os_ + o % os_,
        ],
        axis=1,
    )
    return pts.astype(np.int16)


def points_to_order(vertices: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Indices into ``vertices`` (rows assumed unique) of each row of ``points`` (N, 3).

    Raises
    ------
    ValueError
        When a point is not one of the vertices.
    """
    v = np.asarray(vertices, dtype=np.int64).reshape(-1, 3)
    p = np.asarray(points, dtype=np.int64).reshape(-1, 3)
    n = int(max(v.max(initial=0), p.max(initial=0))) + 1
    vk = (v[:, 0] * n + v[:, 1]) * n + v[:, 2]
    pk = (p[:, 0] * n + p[:, 1]) * n + p[:, 2]
    sort = np.argsort(vk, kind="stable")
    at = np.searchsorted(vk[sort], pk)
    at = np.minimum(at, len(vk) - 1)
    idx = sort[at] if len(vk) else at
    if len(pk) and (len(vk) == 0 or not np.array_equal(vk[idx], pk)):
        raise ValueError("a decoded point is not a vertex of the mesh")
    return idx.astype(np.int64)


def bpt(
    vertices: np.ndarray,
    faces: np.ndarray,
    block_size: int = BLOCK_SIZE,
    offset_size: int = OFFSET_SIZE,
    tokens: np.ndarray | None = None,
) -> Tokenization:
    """The BPT stream of :func:`bptdata.codec.encode` (or the given ``tokens`` of this mesh).

    ``order`` lists patch by patch the centre and the rim vertices, as the stream emits them.
    """
    if tokens is None:
        tokens = encode(vertices, faces, block_size, offset_size)
    tokens = np.asarray(tokens, dtype=np.int32)
    order = points_to_order(vertices, bpt_points(tokens, block_size, offset_size))
    return Tokenization("bpt", tokens, order)


def tokenize(
    vertices: np.ndarray, faces: np.ndarray, tokens: np.ndarray | None = None
) -> dict[str, Tokenization]:
    """Every tokenizer of :data:`TOKENIZERS` on one mesh; ``tokens``: its BPT stream if known."""
    return {
        "vanilla": vanilla(vertices, faces),
        "block": block_only(vertices, faces),
        "amt": amt(vertices, faces),
        "bpt": bpt(vertices, faces, tokens=tokens),
    }


# ---------------------------------------------------------------------------- locality


def avd_sums(points: np.ndarray, max_t: int = AVD_MAX_T, gather_below: int = 512):
    """Per-lag sums of distances in a vertex sequence, the additive parts of AVD@t.

    Parameters
    ----------
    points : (N, 3) number
        The vertex sequence (quantized coordinates), e.g. ``vertices[tokenization.order]``.
    max_t : int
        Largest lag.
    gather_below : int
        Sequences shorter than this are done in one (N, max_t) gather; longer ones one
        vectorized pass per lag (faster once N is large).

    Returns
    -------
    sums : (max_t,) float64
        ``sums[k-1] = sum_{i >= k} ||p_i - p_{i-k}||_2``.
    counts : (max_t,) int64
        ``counts[k-1] = max(N - k, 0)``, the number of pairs at lag ``k``.
    """
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    n = len(p)
    sums = np.zeros(max_t, dtype=np.float64)
    lags = np.arange(1, max_t + 1)
    counts = np.maximum(n - lags, 0).astype(np.int64)
    if n < 2:
        return sums, counts
    if n < gather_below:
        i = np.arange(1, n)
        j = i[:, None] - lags[None, :]  # (N - 1, max_t)
        d = np.linalg.norm(p[i][:, None, :] - p[np.maximum(j, 0)], axis=2)
        sums += np.where(j >= 0, d, 0.0).sum(axis=0)
        return sums, counts
    for k in range(1, min(max_t, n - 1) + 1):
        d = p[k:] - p[:-k]
        sums[k - 1] = np.sqrt(np.einsum("ij,ij->i", d, d)).sum()
    return sums, counts


def avd_curve(sums: np.ndarray, counts: np.ndarray) -> np.ndarray:
    """AVD@t for t = 1..len(sums) from :func:`avd_sums` (summed over any number of meshes).

    ``AVD@t = sum_{k <= t} sums[k-1] / sum_{k <= t} counts[k-1]``: the mean distance over every
    pair (vertex, one of the t vertices before it in the same sequence). NaN where no pair exists.
    """
    s = np.cumsum(np.asarray(sums, dtype=np.float64))
    c = np.cumsum(np.asarray(counts, dtype=np.float64))
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(c > 0, s / np.where(c > 0, c, 1), np.nan)


def avd(points: np.ndarray, max_t: int = AVD_MAX_T) -> np.ndarray:
    """AVD@t, t = 1..max_t, of one vertex sequence (N, 3): see :func:`avd_curve`."""
    return avd_curve(*avd_sums(points, max_t))
