"""The C fast paths of preprocess and of the core metrics (bptdata/_mesh.c) equal numpy exactly.

Exactly, not approximately: the same arrays, the same float64 values, so a dataset's bytes do
not depend on whether the extension was built.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import trimesh
from hypothesis import given, settings
from hypothesis import strategies as st

from bptdata import quantize
from bptdata.metrics import closest_point_distance, decimation_residual, measure
from bptdata.quantize import preprocess

from ..conftest import CORPUS, need_shared

needs_c = pytest.mark.skipif(not quantize.HAVE_C, reason="C fast path (bptdata._mesh) not built")


def assert_same_preprocess(v, f, bits=7):
    for drop in (False, True):
        ref = preprocess(v, f, bits, drop, impl="numpy")
        got = preprocess(v, f, bits, drop)
        assert got.vertices.dtype == ref.vertices.dtype == np.int16
        assert got.faces.dtype == ref.faces.dtype == np.int32
        np.testing.assert_array_equal(got.vertices, ref.vertices)
        np.testing.assert_array_equal(got.faces, ref.faces)
        assert got.collapsed == ref.collapsed
    return ref


def assert_same_metrics(q, raw_vertices):
    if len(q.faces) == 0:
        return
    args = (q.vertices, q.faces, raw_vertices, len(q.faces) + q.collapsed, q.collapsed)
    ref = measure(*args, decimate_min_faces=1 << 40, impl="numpy")
    got = measure(*args, decimate_min_faces=1 << 40)
    for k, x in ref.items():
        y = got[k]
        assert type(x) is type(y), k
        assert x == y or (math.isnan(x) and math.isnan(y)), (k, x, y)


meshes = st.integers(3, 60).flatmap(
    lambda nv: st.tuples(
        st.lists(
            st.tuples(*[st.floats(-1e3, 1e3, allow_nan=False, width=32)] * 3),
            min_size=nv,
            max_size=nv,
        ),
        st.lists(st.tuples(*[st.integers(0, nv - 1)] * 3), min_size=1, max_size=120),
    )
)


@needs_c
@settings(max_examples=300, deadline=None)
@given(meshes, st.sampled_from([3, 5, 7, 8, 10]))
def test_random_soups_match(mesh, bits):
    """Random coordinates and faces: degenerate, repeated, unreferenced, coincident vertices."""
    v, f = np.array(mesh[0], dtype=np.float64), np.array(mesh[1])
    q = assert_same_preprocess(v, f, bits)
    assert_same_metrics(q, v)


@needs_c
@settings(max_examples=60, deadline=None)
@given(st.integers(2, 40), st.integers(2, 40), st.floats(0.01, 100), st.booleans())
def test_grids_and_lattices_match(nx, ny, scale, jitter):
    """Regular grids (lattice share 1, flat vertices) and jittered ones."""
    x, y = np.meshgrid(np.arange(nx), np.arange(ny), indexing="ij")
    rng = np.random.default_rng(nx * 100 + ny)
    z = rng.integers(0, 3, x.shape) if jitter else np.zeros(x.shape)
    v = np.stack([x, y, z], axis=-1).reshape(-1, 3) * scale
    if jitter:
        v = v + rng.normal(0, 1e-3 * scale, v.shape)
    i = np.arange(nx * ny).reshape(nx, ny)
    a, b, c, d = i[:-1, :-1], i[1:, :-1], i[1:, 1:], i[:-1, 1:]
    f = np.concatenate([np.stack([a, b, c], -1), np.stack([a, c, d], -1)]).reshape(-1, 3)
    q = assert_same_preprocess(v, f)
    assert_same_metrics(q, v)


@needs_c
def test_large_meshes_match():
    """Sizes past numpy's 128-element pairwise blocks and 8192-element buffers."""
    for sub in (3, 5):
        m = trimesh.creation.icosphere(subdivisions=sub)
        q = assert_same_preprocess(m.vertices, m.faces)
        assert_same_metrics(q, m.vertices)
    rng = np.random.default_rng(1)
    v = rng.normal(size=(40000, 3))
    f = rng.integers(0, len(v), (60000, 3))
    q = assert_same_preprocess(v, f)
    assert_same_metrics(q, v)


def same_float(a: float, b: float) -> bool:
    return a == b or (math.isnan(a) and math.isnan(b))


@needs_c
def test_decimation_residual_matches():
    """Point-to-face distances in C: spheres, a bumpy grid, random soups (zero-area faces)."""
    rng = np.random.default_rng(3)
    meshes = [trimesh.creation.icosphere(s) for s in (2, 3, 4)]
    meshes.append(trimesh.creation.torus(1, 0.3, 64, 32))
    for m in meshes:
        q = preprocess(m.vertices, m.faces, 7, True)
        a = decimation_residual(q.vertices, q.faces, 0.1, impl="numpy")
        assert a > 0 and same_float(a, decimation_residual(q.vertices, q.faces, 0.1))
    for _ in range(20):
        v = rng.integers(0, 128, (300, 3))
        f = rng.integers(0, 300, (600, 3))
        f[::7, 2] = f[::7, 1]  # zero-area faces: the nearest-corner branch
        a = decimation_residual(v, f, 0.1, impl="numpy")
        assert same_float(a, decimation_residual(v, f, 0.1))


@needs_c
def test_closest_distances_regions():
    """Every region of the triangle (3 corners, 3 edges, inside) and degenerate triangles."""
    from bptdata import _mesh

    rng = np.random.default_rng(4)
    tri = rng.normal(size=(400, 3, 3))
    tri[:50, 2] = tri[:50, 1]  # segments
    tri[50:80, 1:] = tri[50:80, :1]  # points
    pts = rng.normal(size=(400, 3)) * 3
    ref = closest_point_distance(pts, tri)
    got = np.frombuffer(_mesh.closest_distances(pts, tri, np.arange(400)[:, None]), np.float64)
    np.testing.assert_array_equal(got, ref)


@needs_c
def test_input_the_c_path_does_not_take_goes_to_numpy():
    v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]], dtype=float)
    f = np.array([[0, 1, 2], [0, 2, 3]])
    # negative indices wrap in numpy: the C path declines, the answer is numpy's
    assert_same_preprocess(v, f - 4)
    with pytest.raises(IndexError):  # numpy's own error for an index past the end
        preprocess(v, f + 4)
    with pytest.raises(ValueError, match="does not take"):
        preprocess(v, f - 4, impl="c")
    nan = v.copy()
    nan[0, 0] = np.nan  # non-finite: numpy's result, whatever it is, not a C one
    with pytest.raises(ValueError, match="does not take"):
        preprocess(nan, f, impl="c")
    assert_same_preprocess(v, f, bits=12)  # keys past 62 bits: numpy
    with pytest.raises(ValueError, match="impl"):
        preprocess(v, f, impl="fortran")


@needs_c
def test_whole_corpus_matches():
    from bptdata.io.load import load_mesh

    need_shared()
    n = 0
    for p in sorted(CORPUS.rglob("*")):
        if not p.is_file() or p.suffix.lower() not in {".glb", ".obj", ".ply", ".stl", ".off"}:
            continue
        try:
            raw = load_mesh(p)
        except Exception:
            continue
        if not np.isfinite(raw.vertices).all() or raw.faces.max() >= len(raw.vertices):
            continue
        q = assert_same_preprocess(raw.vertices, raw.faces)
        assert_same_metrics(q, raw.vertices)
        if len(q.faces) >= 2000:  # where ingest measures it
            a = decimation_residual(q.vertices, q.faces, impl="numpy")
            assert same_float(a, decimation_residual(q.vertices, q.faces)), p
        n += 1
    assert n > 250


# ---------------------------------------------------------------- the glTF header index

READ = {  # the fields bptdata.io.precheck._gltf_faces reads, by object kind
    "top": {"accessors": "accessor", "meshes": "mesh", "nodes": "node", "scenes": "scene"},
    "accessor": {"count": "int"},
    "mesh": {"primitives": "primitive"},
    "primitive": {"indices": "int|null", "attributes": "attributes"},
    "attributes": {"POSITION": "int|null"},
    "node": {"mesh": "int|null", "children": "ints"},
    "scene": {"nodes": "ints"},
}


def project(doc, kind="top"):
    """What gltf_index keeps of a json.loads document (the same shapes, read fields only)."""
    out = {}
    for key, what in READ[kind].items():
        if key not in doc:
            continue
        val = doc[key]
        if what in READ:
            out[key] = (
                [project(v, what) for v in val]
                if kind == "top" or what in ("primitive",)
                else project(val, what)
            )
        else:
            out[key] = val
    return out


def _index():
    from bptdata import _mesh

    return _mesh.gltf_index


scalars = st.one_of(
    st.integers(-(10**20), 10**20),
    st.floats(allow_nan=False, allow_infinity=False),
    st.booleans(),
    st.none(),
    st.text(max_size=6),
)
json_values = st.recursive(
    scalars,
    lambda kids: (
        st.lists(kids, max_size=4) | st.dictionaries(st.text(max_size=6), kids, max_size=4)
    ),
    max_leaves=12,
)
ints = st.integers(-3, 1 << 40)


def fields(read: dict, canonical: bool):
    """A dict with some of ``read``'s keys (canonical values, or anything) and other keys."""

    def value(what):
        if what == "int":
            return ints
        if what == "int|null":
            return ints | st.none()
        if what == "ints":
            return st.lists(ints, max_size=5)
        if what == "attributes":
            return fields(READ["attributes"], canonical)
        return st.lists(fields(READ[what], canonical), max_size=4)

    known = st.fixed_dictionaries(
        {},
        optional={k: (value(w) if canonical else value(w) | json_values) for k, w in read.items()},
    )
    # other keys: printable ASCII that JSON writes as it is (an escaped key is declined)
    plain = st.characters(min_codepoint=0x20, max_codepoint=0x7E, exclude_characters='"\\')
    names = st.text(plain, max_size=8).filter(lambda k: k not in read)
    other = st.dictionaries(names, json_values, max_size=3)
    return st.tuples(known, other).map(lambda ko: {**ko[1], **ko[0]})


def dumps(doc, style):
    indent, ascii_only = style
    return json.dumps(doc, indent=indent, ensure_ascii=ascii_only).encode()


styles = st.tuples(st.sampled_from([None, 0, 2]), st.booleans())


@needs_c
@settings(max_examples=400, deadline=None)
@given(fields(READ["top"], canonical=True), styles)
def test_gltf_index_reads_canonical_headers_as_json_does(doc, style):
    text = dumps(doc, style)
    got = _index()(text)
    ascii_text = all(b < 0x80 for b in text)
    if ascii_text:  # every canonical ASCII header is taken, not declined
        assert got is not None, text
    if got is not None:
        assert got == project(json.loads(text))


@needs_c
@settings(max_examples=400, deadline=None)
@given(fields(READ["top"], canonical=False), styles)
def test_gltf_index_declines_what_it_would_read_otherwise(doc, style):
    text = dumps(doc, style)
    got = _index()(text)
    if got is not None:
        assert got == project(json.loads(text))


@needs_c
@settings(max_examples=400, deadline=None)
@given(fields(READ["top"], canonical=True), st.data())
def test_gltf_index_never_takes_broken_json(doc, data):
    text = bytearray(dumps(doc, (None, True)))
    for _ in range(data.draw(st.integers(1, 3))):
        k = data.draw(st.integers(0, len(text)))
        op = data.draw(st.sampled_from(["drop", "insert", "replace"]))
        byte = data.draw(st.sampled_from(b'{}[],:"\\ 0-1e.tnfx\x00\xff'))
        if op == "drop" and k < len(text):
            del text[k]
        elif op == "insert":
            text.insert(k, byte)
        elif k < len(text):
            text[k] = byte
    text = bytes(text)
    got = _index()(text)
    try:
        ref = json.loads(text)
    except ValueError:  # JSONDecodeError, UnicodeDecodeError
        assert got is None, text
        return
    if got is not None:
        assert isinstance(ref, dict) and got == project(ref)


@needs_c
def test_gltf_index_edge_cases():
    index = _index()
    assert index(
        b'{"nodes": [{"mesh": 0, "children": [1, 2]}], "x": {"y": [1.5, "\\u00e9"]}} '
    ) == {"nodes": [{"mesh": 0, "children": [1, 2]}]}
    declined = [
        b'{"accessors": [{"count": 3.0}]}',  # a float where an integer is read
        b'{"accessors": [{"count": 3, "count": 4}]}',  # json.loads keeps the last
        b'{"accessors": [{"co\\u0075nt": 3}]}',  # an escaped key may be a read one
        b'{"nodes": [{"children": [true]}]}',  # True is an int to Python
        b'{"x": NaN}',  # Python's json takes it; JSON does not
        b'{"name": "W\xc3\xbcrfel"}',  # non-ASCII: left to json.loads
        b'{"accessors": [{"count": 1234567890123456789}]}',  # 19 digits
        b"[1, 2]",  # not an object
        b'{"a": 1} {"b": 2}',  # extra data
        b'{"a": 01}',
        b'{"a": [1,]}',
        b"{" * 300 + b"}" * 300,  # deeper than 200
    ]
    for text in declined:
        assert index(text) is None, text
    assert index(b'{"meshes": []}') == {"meshes": []}
    with pytest.raises(TypeError):
        index("a str is not bytes")


@needs_c
def test_gltf_index_on_the_corpus():
    """Every glTF/GLB header of the corpus is taken and reads as json.loads reads it."""
    import struct

    need_shared()
    seen = 0
    for p in sorted(CORPUS.rglob("*")):
        if p.suffix.lower() not in (".glb", ".gltf") or not p.is_file():
            continue
        data = p.read_bytes()
        if p.suffix.lower() == ".glb":
            if data[:4] != b"glTF" or len(data) < 20:
                continue
            data = data[20 : 20 + struct.unpack("<I", data[12:16])[0]]
        got = _index()(data)
        assert got is not None and got == project(json.loads(data)), p
        seen += 1
    assert seen >= 230
