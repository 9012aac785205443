"""Surface sampling: points on the quantized surface, exact face normals, area weighting, seeds."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh
from scipy.stats import chisquare

from bptdata.points import NoSurface, face_normals_areas, sample_surface, uid_seed
from bptdata.quantize import dequantize, preprocess


def _sphere():
    m = trimesh.creation.icosphere(subdivisions=2)
    q = preprocess(m.vertices, m.faces)
    return q.vertices, q.faces


def _unequal_mesh():
    """Right triangles of legs 2..100 (areas 2 to 5000, a 2500:1 spread) and two zero-area faces."""
    verts, faces = [], []
    for k, s in enumerate([2, 3, 5, 8, 13, 21, 34, 55, 100]):
        z = 3 * k
        base = len(verts)
        verts += [(0, 0, z), (s, 0, z), (0, s, z)]
        faces.append((base, base + 1, base + 2))
    base = len(verts)
    verts += [(0, 0, 120), (5, 5, 120), (10, 10, 120)]  # collinear: zero area
    faces.append((base, base + 1, base + 2))
    faces.append((0, 0 + 1, 0))  # repeated corner: zero area
    return np.array(verts, np.int16), np.array(faces, np.int32)


def _distance_to_face(points, vertices, faces, face_index):
    tri = dequantize(vertices).astype(np.float64)[faces[face_index]]
    closest = trimesh.triangles.closest_point(tri, points.astype(np.float64))
    return np.linalg.norm(points - closest, axis=1)


def test_points_lie_on_their_face_and_in_the_cube():
    v, f = _sphere()
    pts, nrm, fi = sample_surface(v, f, 20_000, seed=1)
    assert pts.shape == (20_000, 3) and pts.dtype == np.float32
    assert nrm.shape == (20_000, 3) and fi.shape == (20_000,)
    assert np.abs(pts).max() <= 1.0
    assert _distance_to_face(pts, v, f, fi).max() < 1e-6
    # as stored (float16), still within 1e-3 of the surface
    assert _distance_to_face(pts.astype(np.float16).astype(np.float32), v, f, fi).max() < 1e-3


def test_points_cover_the_whole_face():
    # barycentric coordinates reach every corner region: not only one half of the triangle
    v = np.array([[0, 0, 0], [127, 0, 0], [0, 127, 0]], np.int16)
    f = np.array([[0, 1, 2]], np.int32)
    pts, _, _ = sample_surface(v, f, 40_000, seed=3)
    lo, hi = dequantize(np.array([0]))[0], dequantize(np.array([127]))[0]
    u = (pts[:, 0] - lo) / (hi - lo)
    w = (pts[:, 1] - lo) / (hi - lo)
    assert u.min() >= -1e-6 and w.min() >= -1e-6 and (u + w).max() <= 1 + 1e-6
    # uniform on the triangle: P(u < 1/2) = 3/4, mean of u = 1/3
    assert abs((u < 0.5).mean() - 0.75) < 0.01
    assert abs(u.mean() - 1 / 3) < 0.01 and abs(w.mean() - 1 / 3) < 0.01


def test_normals_are_unit_and_equal_their_face_normal():
    v, f = _sphere()
    pts, nrm, fi = sample_surface(v, f, 5_000, seed=2)
    np.testing.assert_allclose(np.linalg.norm(nrm, axis=1), 1.0, atol=1e-6)
    # trimesh's own face normals of the dequantized mesh, computed independently
    mesh = trimesh.Trimesh(dequantize(v), f, process=False)
    np.testing.assert_allclose(nrm, mesh.face_normals[fi], atol=1e-6)
    # outward on a sphere (the reference keeps the winding)
    assert (np.einsum("ij,ij->i", nrm, pts) > 0).all()


def test_sampling_is_area_weighted():
    v, f = _unequal_mesh()
    n = 200_000
    _, _, fi = sample_surface(v, f, n, seed=7)
    counts = np.bincount(fi, minlength=len(f))
    _, areas = face_normals_areas(dequantize(v).astype(np.float64)[f])
    assert (counts[areas == 0] == 0).all(), "zero-area faces must never be sampled"
    pos = areas > 0
    expected = n * areas[pos] / areas[pos].sum()
    assert expected.min() > 5  # the chi-square approximation holds
    assert chisquare(counts[pos], expected).pvalue > 1e-3
    # the test has power: the same counts are far from a uniform choice of faces
    assert chisquare(counts[pos], np.full(pos.sum(), n / pos.sum())).pvalue < 1e-100


def test_seeded_by_uid():
    v, f = _sphere()
    a = sample_surface(v, f, 1000, uid_seed("abc"))
    b = sample_surface(v, f, 1000, uid_seed("abc"))
    c = sample_surface(v, f, 1000, uid_seed("abd"))
    for x, y in zip(a, b):
        np.testing.assert_array_equal(x, y)
    assert not np.array_equal(a[0], c[0])
    assert uid_seed("abc") != uid_seed("abc", salt=1)
    # sha256-based, not Python's per-process salted hash: a fixed value on every run
    assert uid_seed("abc") == 6846612062600926127  # sha256("0:abc"), first 8 bytes LE


def test_all_zero_area_raises():
    v = np.array([[0, 0, 0], [1, 1, 1], [2, 2, 2]], np.int16)
    with pytest.raises(NoSurface, match="zero area"):
        sample_surface(v, np.array([[0, 1, 2]], np.int32), 10, seed=0)
    with pytest.raises(NoSurface):
        sample_surface(v, np.zeros((0, 3), np.int32), 10, seed=0)


def test_float16_storage_error():
    """The error the float16 columns add (documented in docs/dataset-format.md and bptdata.tokenize)."""
    v, f = _sphere()
    pts, nrm, _ = sample_surface(v, f, 50_000, seed=5)
    p16 = pts.astype(np.float16).astype(np.float32)
    assert np.abs(p16 - pts).max() <= 2.0**-12  # half the float16 spacing in [0.5, 1)
    n16 = nrm.astype(np.float16).astype(np.float64)
    cos = np.einsum("ij,ij->i", n16 / np.linalg.norm(n16, axis=1, keepdims=True), nrm)
    assert np.degrees(np.arccos(np.clip(cos, -1, 1))).max() < 0.03
    np.testing.assert_allclose(np.linalg.norm(n16, axis=1), 1.0, atol=2e-3)
