"""The C fast paths of preprocess and of the core metrics (bptdata/_mesh.c) equal numpy exactly.

Exactly, not approximately: the same arrays, the same float64 values, so a dataset's bytes do
not depend on whether the extension was built.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import trimesh
from hypothesis import given, settings
from hypothesis import strategies as st

from bptdata import quantize
from bptdata.metrics import closest_point_distance, decimation_residual, measure
from bptdata.quantize import preprocess

from .conftest import CORPUS, need_shared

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
    from bptdata.load import load_mesh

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
