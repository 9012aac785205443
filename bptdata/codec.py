"""BPT encode and decode: blocked, patchified tokens for quantized triangle meshes.

The stream is exactly the one of the authors' released serializer (docs/codec.md, "The token
stream"). ``encode`` takes the output of :func:`bptdata.quantize.preprocess`; ``decode`` returns
triangles of quantized points. A malformed stream raises :class:`MalformedTokens` (what and
where), or, with :func:`decode_lenient`, gives back what it could decode and a count of what it
skipped.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .constants import BLOCK_SIZE, OFFSET_SIZE, Vocab

try:  # the C fast path (bptdata/_bpt.c); without it everything below runs in Python
    from . import _bpt
except ImportError:  # pragma: no cover - depends on the build
    _bpt = None

#: whether the C fast path of :func:`encode` is built and importable
HAVE_C = _bpt is not None


class MalformedTokens(ValueError):
    """A token stream that does not decode; ``position`` is the token index at fault."""

    def __init__(self, message: str, position: int | None = None):
        self.position = position
        super().__init__(message if position is None else f"{message} (at token {position})")


# ---------------------------------------------------------------------------- patches


def patches(faces: np.ndarray) -> list[list[int]]:
    """Aggregate faces into patches (centre, rim...) in the reference's order.

    Parameters
    ----------
    faces : (F, 3) int
        Faces in the order of :func:`bptdata.quantize.preprocess`.

    Returns
    -------
    list of vertex lists; patch ``[c, r1, ..., rn]`` stands for faces ``(c, r_i, r_i+1)``.

    Notes
    -----
    This is the readable reference. It re-sorts a centre's remaining fan at each of its patches,
    so a vertex that opens k patches costs O(k * its faces); the C fast path used by
    :func:`encode` (``bptdata/_bpt.c``) keeps each fan between patches and stays linear.
    """
    faces = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    nf = len(faces)
    if nf == 0:
        return []
    nv = int(faces.max()) + 1
    flat = faces.reshape(-1)
    counts = np.bincount(flat, minlength=nv).tolist()
    # faces of each vertex, in face order (CSR)
    order = np.argsort(flat, kind="stable")
    starts = np.concatenate([[0], np.cumsum(np.bincount(flat, minlength=nv))]).tolist()
    incident = (order // 3).tolist()
    live_end = starts[1:]  # end of each vertex's live (not yet pruned) faces
    fl = faces.tolist()
    visited = [False] * nf
    result = []
    nxt = 0
    while True:
        while nxt < nf and visited[nxt]:
            nxt += 1
        if nxt == nf:
            break
        face = fl[nxt]
        # 2. centre: corner with the most unvisited faces, ties to the earliest corner
        centre = face[0]
        if counts[face[1]] > counts[centre]:
            centre = face[1]
        if counts[face[2]] > counts[centre]:
            centre = face[2]
        # 3. the centre's unvisited faces as sorted (u, v, face) with u < v
        pairs = []
        live = starts[centre]  # visited faces are pruned from the centre's list as we go
        for i in range(starts[centre], live_end[centre]):
            fi = incident[i]
            if visited[fi]:
                continue
            incident[live] = fi
            live += 1
            a, b, c = fl[fi]
            if a == centre:
                u, v = b, c
            elif b == centre:
                u, v = c, a
            else:
                u, v = a, b
            pairs.append((u, v, fi) if u < v else (v, u, fi))
        live_end[centre] = live
        pairs.sort()
        # pairs containing each rim vertex, in sorted order
        by_vertex: dict[int, list[int]] = {}
        for k, (u, v, _) in enumerate(pairs):
            by_vertex.setdefault(u, []).append(k)
            by_vertex.setdefault(v, []).append(k)
        # 4. start: the smallest rim vertex in exactly one pair, else u of the first pair
        ends = [x for x, ks in by_vertex.items() if len(ks) == 1]
        start = min(ends) if ends else pairs[0][0]
        # 5. walk
        used = [False] * len(pairs)
        rim = [start]
        walked = []
        cur = start
        head = dict.fromkeys(by_vertex, 0)  # used pairs of a list come first: skip them once
        while True:
            ks, h = by_vertex[cur], head[cur]
            while h < len(ks) and used[ks[h]]:
                h += 1
            head[cur] = h
            if h == len(ks):
                break
            k = ks[h]
            used[k] = True
            u, v, fi = pairs[k]
            cur = v if u == cur else u
            rim.append(cur)
            walked.append(fi)
        # 6. orientation from the last face (in face order) on (centre, rim[0], rim[1])
        r0, r1 = rim[0], rim[1]
        lo, hi = (r0, r1) if r0 < r1 else (r1, r0)
        decider = max(fi for u, v, fi in pairs if u == lo and v == hi)
        a, b, c = fl[decider]
        if (a, b, c) not in ((centre, r0, r1), (r0, r1, centre), (r1, centre, r0)):
            rim.reverse()
        # 7. bookkeeping
        for fi in walked:
            visited[fi] = True
            a, b, c = fl[fi]
            counts[a] -= 1
            counts[b] -= 1
            counts[c] -= 1
        result.append([centre, *rim])
    return result


# ---------------------------------------------------------------------------- encode


def encode(
    vertices: np.ndarray,
    faces: np.ndarray,
    block_size: int = BLOCK_SIZE,
    offset_size: int = OFFSET_SIZE,
    impl: str = "auto",
) -> np.ndarray:
    """BPT tokens of a quantized mesh.

    Parameters
    ----------
    vertices : (V, 3) int
        Quantized coordinates in ``[0, block_size * offset_size)``, axis order (x, y, z).
    faces : (F, 3) int
        Faces in the reference order (as :func:`bptdata.quantize.preprocess` returns them).
    block_size, offset_size : int
        Blocks per axis and offsets per block per axis (8 and 16 in the reference).
    impl : {"auto", "c", "python"}
        ``"auto"`` uses the C fast path when it is built (:data:`HAVE_C`), else Python;
        both give identical tokens.

    Returns
    -------
    (T,) int32 token ids in ``[0, Vocab(block_size, offset_size).size)``, no BOS/EOS.

    Raises
    ------
    ValueError
        On coordinates outside ``[0, block_size * offset_size)``, a face index outside
        ``[0, V)`` or a face that repeats a vertex.
    """
    if impl not in ("auto", "c", "python"):
        raise ValueError(f"impl must be 'auto', 'c' or 'python', not {impl!r}")
    if impl == "c" and _bpt is None:
        raise RuntimeError("the C codec (bptdata._bpt) is not built; reinstall with a C compiler")
    if impl != "python" and _bpt is not None:
        v32 = _int32(vertices, "vertex coordinates").reshape(-1, 3)
        f32 = _int32(faces, "face indices").reshape(-1, 3)
        return np.frombuffer(_bpt.encode(v32, f32, block_size, offset_size), dtype=np.int32)
    return _encode_python(vertices, faces, block_size, offset_size)


def _int32(a, what: str) -> np.ndarray:
    """``a`` as a C-contiguous int32 array, refusing values that int32 would wrap."""
    a = np.asarray(a)
    if (a.dtype.kind in "iub" and a.dtype.itemsize < 4) or a.dtype == np.int32:
        return np.ascontiguousarray(a, dtype=np.int32)
    a = np.asarray(a, dtype=np.int64)
    if a.size and (a.min() < np.iinfo(np.int32).min or a.max() > np.iinfo(np.int32).max):
        raise ValueError(f"{what} out of range")
    return np.ascontiguousarray(a, dtype=np.int32)


def _encode_python(vertices, faces, block_size: int, offset_size: int) -> np.ndarray:
    """The readable reference of :func:`encode` (same checks, same tokens)."""
    vocab = Vocab(block_size, offset_size)
    v = np.asarray(vertices, dtype=np.int64).reshape(-1, 3)
    if len(v) and (v.min() < 0 or v.max() >= vocab.resolution):
        raise ValueError(f"vertex coordinates must lie in [0, {vocab.resolution})")
    f = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    bad = np.flatnonzero(((f < 0) | (f >= len(v))).any(axis=1))
    if len(bad):
        raise ValueError(f"face {bad[0]} has a vertex index outside [0, {len(v)})")
    bad = np.flatnonzero((f[:, 0] == f[:, 1]) | (f[:, 1] == f[:, 2]) | (f[:, 0] == f[:, 2]))
    if len(bad):
        raise ValueError(f"face {bad[0]} repeats a vertex (degenerate)")
    hi = v // offset_size
    lo = v % offset_size
    blocks = ((hi[:, 0] * block_size + hi[:, 1]) * block_size + hi[:, 2]).tolist()
    offsets = (
        vocab.offset_start + (lo[:, 0] * offset_size + lo[:, 1]) * offset_size + lo[:, 2]
    ).tolist()
    patch_start = vocab.patch_start
    out: list[int] = []
    for i, patch in enumerate(patches(f)):
        centre = patch[0]
        prev = blocks[centre]
        out.append(prev if i == 0 else patch_start + prev)
        out.append(offsets[centre])
        force = i > 0  # first rim vertex after a patch-start always repeats its block
        for x in patch[1:]:
            b = blocks[x]
            if force or b != prev:
                out.append(b)
                prev = b
                force = False
            out.append(offsets[x])
    return np.asarray(out, dtype=np.int32)


# ---------------------------------------------------------------------------- decode


@dataclass(frozen=True)
class Decoded:
    """What :func:`decode_lenient` could read: triangles (F, 3, 3) and a count skipped."""

    triangles: np.ndarray
    skipped: int


def _decode_valid(t: np.ndarray, vocab: Vocab) -> np.ndarray | None:
    """Vectorized decode of a well-formed stream; None if anything is malformed.

    Gives exactly the triangles of the token-by-token reader below on every stream it accepts,
    and leaves every malformed one to that reader (which raises or skips with a position).
    """
    t = t.astype(np.int64, copy=False)
    bs, os_ = vocab.block_size, vocab.offset_size
    nb, off0, ps0 = vocab.num_blocks, vocab.offset_start, vocab.patch_start
    if t.min() < 0 or t.max() >= vocab.size:
        return None
    is_block = (t < nb) | (t >= ps0)
    if not is_block[0] or is_block[-1] or (is_block[:-1] & is_block[1:]).any():
        return None  # offset before any block, dangling block, block without offset
    pos = np.arange(len(t))
    last_block = np.maximum.accumulate(np.where(is_block, pos, 0))
    off_pos = np.flatnonzero(~is_block)
    b = t[last_block[off_pos]]
    b = np.where(b >= ps0, b - ps0, b)
    o = t[off_pos] - off0
    pts = np.stack(
        [
            (b // (bs * bs)) * os_ + o // (os_ * os_),
            ((b // bs) % bs) * os_ + (o // os_) % os_,
            (b % bs) * os_ + o % os_,
        ],
        axis=1,
    )
    patch = np.cumsum(t >= ps0)[off_pos]  # patch number of each vertex, non-decreasing
    first = np.flatnonzero(np.diff(patch, prepend=-1))  # first vertex of each patch
    sizes = np.diff(first, append=len(patch))
    if (sizes < 3).any():
        return None
    start = np.repeat(first, sizes)
    j = np.flatnonzero(np.arange(len(patch)) - start >= 2)  # each vertex closes one face
    tri = np.stack([pts[start[j]], pts[j - 1], pts[j]], axis=1)
    a, b2, c = tri[:, 0], tri[:, 1], tri[:, 2]
    if ((a == b2).all(1) | (b2 == c).all(1) | (a == c).all(1)).any():
        return None  # degenerate face
    return tri.astype(np.int16)


def _as_token_array(tokens, lenient: bool) -> np.ndarray | None:
    """``tokens`` as a 1-D integer array; None (lenient) or MalformedTokens when it is not one."""
    try:
        t = np.asarray(tokens)
    except (ValueError, TypeError) as exc:  # ragged or nested input
        if lenient:
            return None
        raise MalformedTokens(f"tokens are not a flat sequence of integers ({exc})") from exc
    if t.ndim > 1 and not lenient:
        raise MalformedTokens(f"tokens must be one-dimensional, got shape {t.shape}")
    t = t.reshape(-1)
    if t.dtype == object:  # Python ints too large for int64, or mixed objects
        ints = [x if isinstance(x, int) and not isinstance(x, bool) else None for x in t.tolist()]
        if any(x is None for x in ints):
            if lenient:
                return None
            raise MalformedTokens("tokens must be integers, got non-integer objects")
        for pos, x in enumerate(ints):  # beyond int64: outside the vocabulary anyway
            if not -(2**63) <= x < 2**63 and not lenient:
                raise MalformedTokens(f"token id {x} outside the vocabulary", pos)
        return np.array([x if -(2**63) <= x < 2**63 else -1 for x in ints], dtype=np.int64)
    if not np.issubdtype(t.dtype, np.integer):
        if lenient:
            return None
        raise MalformedTokens(f"tokens must be integers, got dtype {t.dtype}")
    return t


def _decode(tokens, vocab: Vocab, lenient: bool, vectorized: bool = True) -> Decoded:
    t = _as_token_array(tokens, lenient)
    if t is None:  # lenient, and nothing in it is a token
        try:
            count = max(len(tokens), 1)
        except TypeError:  # a scalar or None
            count = 1
        return Decoded(np.zeros((0, 3, 3), np.int16), count)
    if t.size == 0:
        if lenient:
            return Decoded(np.zeros((0, 3, 3), np.int16), 0)
        raise MalformedTokens("empty token stream")
    fast = _decode_valid(t, vocab) if vectorized else None
    if fast is not None:
        return Decoded(fast, 0)
    # a stream with anything wrong in it: the token-by-token reader says what and where
    bs, os_ = vocab.block_size, vocab.offset_size
    nb, off0, ps0, size = vocab.num_blocks, vocab.offset_start, vocab.patch_start, vocab.size

    def block_xyz(b):
        return (b // (bs * bs)) * os_, ((b // bs) % bs) * os_, (b % bs) * os_

    tris: list[tuple] = []
    skipped = 0
    patch: list[tuple] = []
    patch_pos = 0
    block = None  # current block origin
    pending = -1  # position of a block token still waiting for its offset

    def fail(msg, pos):
        raise MalformedTokens(msg, pos)

    def close(pos):
        nonlocal skipped
        if not patch:
            return
        if len(patch) < 3:
            if not lenient:
                fail(f"patch with {len(patch)} vertices (a patch needs at least 3)", patch_pos)
            skipped += 1
            return
        c = patch[0]
        for r1, r2 in zip(patch[1:-1], patch[2:]):
            if c == r1 or r1 == r2 or c == r2:
                if not lenient:
                    fail("degenerate face (a vertex repeated)", patch_pos)
                skipped += 1
                continue
            tris.append((c, r1, r2))

    for pos, tok in enumerate(t.tolist()):
        if tok < 0 or tok >= size:
            if not lenient:
                fail(f"token id {tok} outside the vocabulary [0, {size})", pos)
            skipped += 1
            continue
        if tok < nb or tok >= ps0:  # block or patch-start block
            if pending >= 0:
                if not lenient:
                    fail("block token not followed by an offset", pending)
                skipped += 1
            if tok >= ps0:
                close(pos)
                patch = []
                patch_pos = pos
                tok -= ps0
            block = block_xyz(tok)
            pending = pos
        else:  # offset
            if block is None:
                if not lenient:
                    fail("offset token before any block token", pos)
                skipped += 1
                continue
            o = tok - off0
            patch.append(
                (block[0] + o // (os_ * os_), block[1] + (o // os_) % os_, block[2] + o % os_)
            )
            pending = -1
    if pending >= 0:
        if not lenient:
            fail("stream ends with a block token and no offset", pending)
        skipped += 1
    close(len(t))
    tri = np.asarray(tris, dtype=np.int16).reshape(-1, 3, 3)
    return Decoded(tri, skipped)


def decode(tokens, block_size: int = BLOCK_SIZE, offset_size: int = OFFSET_SIZE) -> np.ndarray:
    """Triangles of a BPT stream.

    Parameters
    ----------
    tokens : (T,) int
        Token ids, no BOS/EOS.

    Returns
    -------
    (F, 3, 3) int16: quantized (x, y, z) of each face's corners, in stream order.

    Raises
    ------
    MalformedTokens
        On an empty stream, an offset before any block, a block without its offset, a patch
        of fewer than three vertices, a degenerate face or an id outside the vocabulary.
    """
    return _decode(tokens, Vocab(block_size, offset_size), lenient=False).triangles


def decode_lenient(tokens, block_size: int = BLOCK_SIZE, offset_size: int = OFFSET_SIZE) -> Decoded:
    """Like :func:`decode`, but skip what is malformed and count it instead of raising."""
    return _decode(tokens, Vocab(block_size, offset_size), lenient=True)


def triangles_to_mesh(triangles: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Merge equal corner points: (F, 3, 3) triangles to (vertices (V, 3), faces (F, 3))."""
    tri = np.asarray(triangles).reshape(-1, 3)
    if len(tri) == 0:
        return np.zeros((0, 3), np.int16), np.zeros((0, 3), np.int32)
    verts, inverse = np.unique(tri, axis=0, return_inverse=True)
    return verts.astype(np.int16), inverse.reshape(-1, 3).astype(np.int32)


def mesh_triangles(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(F, 3, 3) corner coordinates of a mesh's faces."""
    return np.asarray(vertices)[np.asarray(faces, dtype=np.int64)]


def face_set(triangles: np.ndarray) -> set[tuple]:
    """Faces as a set of unordered corner triples, for comparing meshes up to order."""
    tri = np.asarray(triangles).reshape(-1, 3, 3)
    keys = [tuple(sorted(map(tuple, t))) for t in tri.tolist()]
    return set(keys)
