"""Properties of the BPT codec on generated meshes and on malformed token streams.

Round trip: for every generated mesh m = preprocess(v, f), decoding encode(m) gives m's faces
(as a multiset of quantized triangles). The C fast path and the Python reference give the same
patches and tokens. A malformed stream either decodes or raises MalformedTokens, never another
exception; the lenient decoder never raises on integers and returns only valid triangles.
"""

from __future__ import annotations

from collections import Counter

import numpy as np
import pytest
import trimesh
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from bptdata import codec, quantize
from bptdata.codec import (
    MalformedTokens,
    decode,
    decode_lenient,
    encode,
    mesh_triangles,
    patches,
)
from bptdata.constants import DEFAULT_VOCAB
from bptdata.quantize import preprocess

from .conftest import GOLDEN, golden_paths, need_shared

SETTINGS = settings(max_examples=250, deadline=None, suppress_health_check=[HealthCheck.too_slow])
needs_c = pytest.mark.skipif(not codec.HAVE_C, reason="C codec (bptdata._bpt) not built")

# ---------------------------------------------------------------------------- generated meshes


def _grid(rng, n, m):
    """(n+1) x (m+1) height field, each quad split along a random diagonal."""
    x, y = np.meshgrid(np.arange(n + 1), np.arange(m + 1), indexing="ij")
    v = np.stack([x, y, rng.normal(0, 0.3, x.shape)], axis=-1).reshape(-1, 3).astype(float)
    i = (np.arange(n)[:, None] * (m + 1) + np.arange(m)[None, :]).reshape(-1)
    a, b, c, d = i, i + 1, i + m + 1, i + m + 2
    flip = rng.random(len(i)) < 0.5
    f1 = np.where(flip[:, None], np.stack([a, c, d], 1), np.stack([a, c, b], 1))
    f2 = np.where(flip[:, None], np.stack([a, d, b], 1), np.stack([b, c, d], 1))
    return v, np.concatenate([f1, f2])


def _fan(rng, k, closed):
    """A centre and a ring of k vertices; closed fans wrap around, open ones lose a face."""
    t = np.sort(rng.uniform(0, 2 * np.pi, k))
    ring = np.stack([np.cos(t), np.sin(t), rng.normal(0, 0.1, k)], axis=1)
    v = np.concatenate([[[0.0, 0.0, rng.normal()]], ring])
    f = np.array([[0, 1 + i, 1 + (i + 1) % k] for i in range(k)])
    if not closed:
        f = np.delete(f, rng.integers(k), axis=0)
    return v, f


def _closed(rng, kind):
    if kind == 0:
        m = trimesh.creation.icosphere(subdivisions=int(rng.integers(0, 3)))
    elif kind == 1:
        m = trimesh.creation.box(extents=rng.uniform(0.2, 2.0, 3))
    elif kind == 2:
        m = trimesh.creation.cylinder(radius=0.5, height=rng.uniform(0.2, 3), sections=12)
    else:
        m = trimesh.creation.capsule(height=1.0, radius=0.4, count=[8, 8])
    v = np.asarray(m.vertices) @ _rotation(rng)
    return v, np.asarray(m.faces)


def _rotation(rng):
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    return q


@st.composite
def meshes(draw):
    """(vertices float (V, 3), faces int (F, 3)) of one of several kinds of mesh."""
    kind = draw(
        st.sampled_from(
            ["soup", "grid", "fan", "closed", "open", "nonmanifold", "duplicates", "tiny", "int"]
        )
    )
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    if kind == "soup":
        n = draw(st.integers(3, 60))
        v = rng.normal(size=(n, 3))
        f = rng.integers(0, n, size=(draw(st.integers(1, 80)), 3))
    elif kind == "grid":
        v, f = _grid(rng, draw(st.integers(1, 12)), draw(st.integers(1, 12)))
    elif kind == "fan":
        v, f = _fan(rng, draw(st.integers(3, 24)), draw(st.booleans()))
    elif kind == "closed":
        v, f = _closed(rng, draw(st.integers(0, 3)))
    elif kind == "open":
        v, f = _closed(rng, draw(st.integers(0, 3)))
        f = f[rng.random(len(f)) < draw(st.floats(0.2, 0.95))]
    elif kind == "nonmanifold":
        v, f = _closed(rng, draw(st.integers(0, 3))) if rng.random() < 0.5 else _grid(rng, 4, 4)
        # hang 1-4 extra triangles on random edges: 3+ faces per edge
        extra_v, extra_f = [], []
        for _ in range(draw(st.integers(1, 12))):
            a, b = f[rng.integers(len(f))][rng.permutation(3)[:2]]
            for _ in range(int(rng.integers(1, 5))):
                extra_f.append([a, b, len(v) + len(extra_v)])
                extra_v.append(rng.normal(size=3))
        v = np.concatenate([v, np.array(extra_v)])
        f = np.concatenate([f, np.array(extra_f)])
    elif kind == "duplicates":
        v, f = _closed(rng, draw(st.integers(0, 3))) if rng.random() < 0.5 else _grid(rng, 3, 5)
        dup = f[rng.integers(0, len(f), draw(st.integers(1, 30)))]
        # same vertex set: repeated as is, rotated, or with the opposite winding
        dup = np.where((rng.random(len(dup)) < 0.5)[:, None], np.roll(dup, 1, axis=1), dup[:, ::-1])
        f = np.concatenate([f, dup, f[: draw(st.integers(0, 5))]])
    elif kind == "tiny":
        v, f = _closed(rng, draw(st.integers(0, 3)))
        # a small copy far below one quantization step: collapses to points and slivers
        scale = draw(st.sampled_from([1e-6, 1e-3, 5e-3, 2e-2]))
        v = np.concatenate([v, v * scale + rng.normal(size=3) * 0.3])
        f = np.concatenate([f, f + len(v) // 2])
        if rng.random() < 0.2:  # everything tiny but one vertex: nearly all faces collapse
            v = v * 1e-6
            v[0] = 1.0
    else:  # random integer coordinates in 0..127, as stored quantized meshes are
        n = draw(st.integers(3, 40))
        v = rng.integers(0, 128, size=(n, 3)).astype(float)
        f = rng.integers(0, n, size=(draw(st.integers(1, 60)), 3))
    return np.asarray(v, dtype=float), np.asarray(f, dtype=np.int64)


def _multiset(triangles) -> Counter:
    tri = np.asarray(triangles).reshape(-1, 3, 3)
    return Counter(tuple(sorted(map(tuple, t))) for t in tri.tolist())


# ---------------------------------------------------------------------------- round trip


@SETTINGS
@given(meshes(), st.booleans())
def test_round_trip(mesh, drop_duplicates):
    v, f = mesh
    q = preprocess(v, f, drop_duplicate_faces=drop_duplicates)
    tokens = encode(q.vertices, q.faces)
    assert tokens.dtype == np.int32 and tokens.flags.writeable
    if len(q.faces) == 0:
        assert len(tokens) == 0
        return
    assert tokens.min() >= 0 and tokens.max() < DEFAULT_VOCAB.size
    tri = decode(tokens)
    assert _multiset(tri) == _multiset(mesh_triangles(q.vertices, q.faces))
    # the vectorized decoder and the token-by-token reader agree exactly, order included
    slow = codec._decode(tokens, DEFAULT_VOCAB, lenient=False, vectorized=False)
    np.testing.assert_array_equal(tri, slow.triangles)
    lenient = decode_lenient(tokens)
    assert lenient.skipped == 0
    np.testing.assert_array_equal(lenient.triangles, tri)


@needs_c
@SETTINGS
@given(meshes(), st.booleans())
def test_c_matches_python(mesh, drop_duplicates):
    v, f = mesh
    q = preprocess(v, f, drop_duplicate_faces=drop_duplicates)
    faces32 = np.ascontiguousarray(q.faces, dtype=np.int32)
    assert codec._bpt.patches(faces32, len(q.vertices)) == patches(q.faces)
    py = encode(q.vertices, q.faces, impl="python")
    np.testing.assert_array_equal(encode(q.vertices, q.faces, impl="c"), py)


@needs_c
@SETTINGS
@given(st.integers(0, 2**32 - 1), st.integers(3, 30), st.integers(1, 120))
def test_c_matches_python_any_face_order(seed, nv, nf):
    """Both implement the same aggregation on faces in any order, not only the reference's."""
    rng = np.random.default_rng(seed)
    f = np.array([rng.choice(nv, 3, replace=False) for _ in range(nf)])
    v = rng.integers(0, 128, size=(nv, 3))
    faces32 = np.ascontiguousarray(f, dtype=np.int32)
    assert codec._bpt.patches(faces32, nv) == patches(f)
    np.testing.assert_array_equal(encode(v, f, impl="c"), encode(v, f, impl="python"))


@needs_c
@SETTINGS
@given(st.integers(0, 2**32 - 1), st.integers(4, 7), st.integers(2, 60))
def test_c_matches_python_few_vertices(seed, nv, nf):
    """Dense duplicates, both windings, 3+ faces per edge: ties and stale pairs everywhere."""
    rng = np.random.default_rng(seed)
    f = np.array([rng.choice(nv, 3, replace=False) for _ in range(nf)])
    v = rng.integers(0, 128, size=(nv, 3))
    q = preprocess(v.astype(float), f)
    for faces in (f, q.faces):
        faces32 = np.ascontiguousarray(faces, dtype=np.int32)
        assert codec._bpt.patches(faces32, int(faces32.max()) + 1) == patches(faces)


@needs_c
def test_c_matches_python_golden():
    need_shared()
    for rel in golden_paths():
        g = np.load(GOLDEN / f"{rel}.npz")
        c = encode(g["vertices"], g["faces"], impl="c")
        np.testing.assert_array_equal(c, g["tokens"], err_msg=rel)
        np.testing.assert_array_equal(encode(g["vertices"], g["faces"], impl="python"), c)


@needs_c
def test_c_hub_vertex_is_not_quadratic():
    """A vertex that is centre of thousands of patches (a 'bowtie' of disjoint triangles)."""
    k = 20_000
    cells = np.random.default_rng(0).choice(128**3, size=2 * k + 1, replace=False)
    v = np.stack([cells // 128**2, (cells // 128) % 128, cells % 128], axis=1)
    f = np.stack([np.zeros(k, int), 1 + 2 * np.arange(k), 2 + 2 * np.arange(k)], axis=1)
    tokens = encode(v, f, impl="c")  # a rescan per patch would be ~4e8 steps here
    assert _multiset(decode(tokens)) == _multiset(mesh_triangles(v, f))
    small = f[:300]
    np.testing.assert_array_equal(encode(v, small, impl="c"), encode(v, small, impl="python"))


def test_encode_falls_back_to_python_without_c(monkeypatch):
    v = np.array([[0, 0, 0], [17, 0, 0], [0, 1, 0], [0, 0, 40]])
    f = np.array([[0, 1, 2], [0, 2, 3], [0, 3, 1]])
    expected = encode(v, f, impl="python")
    monkeypatch.setattr(codec, "_bpt", None)
    np.testing.assert_array_equal(encode(v, f), expected)
    with pytest.raises(RuntimeError, match="not built"):
        encode(v, f, impl="c")
    with pytest.raises(ValueError, match="impl must be"):
        encode(v, f, impl="fortran")


@pytest.mark.parametrize("impl", ["python", pytest.param("c", marks=needs_c)])
def test_encode_rejects_bad_input(impl):
    v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0]])
    with pytest.raises(ValueError, match=r"coordinates must lie in \[0, 128\)"):
        encode(v + 127, [[0, 1, 2]], impl=impl)
    with pytest.raises(ValueError, match=r"face 1 has a vertex index outside \[0, 3\)"):
        encode(v, [[0, 1, 2], [0, 1, 3]], impl=impl)
    with pytest.raises(ValueError, match="face 1 repeats a vertex"):
        encode(v, [[0, 1, 2], [0, 1, 1]], impl=impl)
    assert len(encode(v, np.zeros((0, 3), int), impl=impl)) == 0


@settings(max_examples=60, deadline=None)
@given(meshes(), st.sampled_from([5, 7, 8]), st.booleans())
def test_preprocess_face_sort_paths_agree(mesh, bits, drop_duplicates):
    """The one-key argsort of faces equals the lexsort used for huge vertex counts."""
    q = preprocess(*mesh, bits=bits, drop_duplicate_faces=drop_duplicates)
    saved = quantize._ONE_KEY_MAX_VERTICES
    quantize._ONE_KEY_MAX_VERTICES = 0
    try:
        r = preprocess(*mesh, bits=bits, drop_duplicate_faces=drop_duplicates)
    finally:
        quantize._ONE_KEY_MAX_VERTICES = saved
    np.testing.assert_array_equal(q.vertices, r.vertices)
    np.testing.assert_array_equal(q.faces, r.faces)
    assert q.collapsed == r.collapsed


# ---------------------------------------------------------------------------- malformed streams


def _check_stream(tokens):
    """decode returns or raises MalformedTokens; decode_lenient never raises."""
    try:
        tri = decode(tokens)
    except MalformedTokens as exc:
        assert str(exc)
        tri = None
    res = decode_lenient(tokens)
    t = res.triangles
    assert t.ndim == 3 and t.shape[1:] == (3, 3)
    assert ((t >= 0) & (t < DEFAULT_VOCAB.resolution)).all()
    a, b, c = t[:, 0], t[:, 1], t[:, 2]
    assert not ((a == b).all(1) | (b == c).all(1) | (a == c).all(1)).any()
    assert res.skipped >= 0
    if tri is not None:  # a stream decode accepts is one lenient decodes the same way
        assert res.skipped == 0
        np.testing.assert_array_equal(t, tri)


token_ids = st.one_of(
    st.integers(0, DEFAULT_VOCAB.size - 1),
    st.integers(-(2**40), 2**40),
    st.sampled_from([0, 511, 512, 4607, 4608, 5119, 5120, -1]),
)


@settings(max_examples=300, deadline=None)
@given(st.lists(token_ids, max_size=60))
def test_random_streams(tokens):
    _check_stream(np.array(tokens, dtype=np.int64))


@SETTINGS
@given(meshes(), st.data())
def test_truncated_and_mutated_streams(mesh, data):
    q = preprocess(*mesh)
    tokens = encode(q.vertices, q.faces)
    n = len(tokens)
    _check_stream(tokens[: data.draw(st.integers(0, n))])
    if n == 0:
        return
    t = tokens.astype(np.int64)
    for _ in range(data.draw(st.integers(1, 4))):
        op = data.draw(st.sampled_from(["set", "delete", "insert"]))
        i = data.draw(st.integers(0, len(t) - 1)) if len(t) else 0
        if op == "set" and len(t):
            t[i] = data.draw(token_ids)
        elif op == "delete" and len(t):
            t = np.delete(t, i)
        else:
            t = np.insert(t, i, data.draw(token_ids))
    _check_stream(t)
    _check_stream(t.astype(np.int32) if np.abs(t).max(initial=0) < 2**31 else t)


# ---------------------------------------------------------------------------- documented errors


def _raises(tokens, match, position):
    with pytest.raises(MalformedTokens, match=match) as info:
        decode(np.array(tokens, dtype=np.int64))
    assert info.value.position == position
    if position is not None:
        assert f"(at token {position})" in str(info.value)
    decode_lenient(np.array(tokens, dtype=np.int64))  # never raises on integers


B, O, P = 0, DEFAULT_VOCAB.offset_start, DEFAULT_VOCAB.patch_start  # block, offset, patch-start


def test_error_empty():
    _raises([], "empty token stream", None)
    assert decode_lenient(np.array([], dtype=np.int64)).triangles.shape == (0, 3, 3)


def test_error_offset_before_block():
    _raises([O + 1, B, O, O + 1, O + 2], "offset token before any block token", 0)


def test_error_short_patch():
    # second patch (starting at token 8) has only two vertices
    good = [B, O, O + 1, O + 2]
    _raises([*good, P, B, O], "block token not followed by an offset", 4)
    _raises([*good, P + 1, O, B, O + 5], r"patch with 2 vertices \(a patch needs at least 3\)", 4)
    _raises([B, O, O + 1], "patch with 2 vertices", 0)
    res = decode_lenient(np.array([*good, P + 1, O, B, O + 5]))
    assert res.skipped == 1 and len(res.triangles) == 1


def test_error_out_of_vocabulary():
    size = DEFAULT_VOCAB.size
    _raises([B, O, O + 1, size], rf"token id {size} outside the vocabulary \[0, {size}\)", 3)
    _raises([B, O, -7, O + 1, O + 2], r"token id -7 outside the vocabulary", 2)
    res = decode_lenient(np.array([B, O, -7, O + 1, O + 2]))
    assert res.skipped == 1 and len(res.triangles) == 1


def test_error_dangling_block():
    _raises([B, O, O + 1, O + 2, B + 3], "stream ends with a block token and no offset", 4)
    _raises([B, O, B + 1, B + 2, O, O + 3], "block token not followed by an offset", 2)


def test_error_degenerate_face():
    _raises([B, O, O + 1, O + 1], r"degenerate face \(a vertex repeated\)", 0)


def test_error_not_integers():
    with pytest.raises(MalformedTokens, match="tokens must be integers"):
        decode(np.array([0.0, 512.0, 513.0]))


@pytest.mark.parametrize(
    "bad",
    [
        [[0, 512], [1]],  # ragged
        [0, [512]],  # nested
        [True, False],  # bools are not token ids
        [0.5, 512.0],
        "abc",
        None,
        [0, 2**70, 513],  # beyond int64
        np.zeros((2, 3), dtype=np.int64),  # 2-D
    ],
)
def test_non_token_input_is_malformed_not_a_crash(bad):
    with pytest.raises(MalformedTokens):
        decode(bad)
    res = decode_lenient(bad)  # never raises; nothing valid in these decodes to a face
    assert res.triangles.shape == (0, 3, 3) and res.skipped >= 1
