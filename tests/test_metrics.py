"""Per-mesh metrics on meshes whose answers are known."""

from __future__ import annotations

import math

import numpy as np
import trimesh

from bptdata import metrics as M
from bptdata.quantize import preprocess


def quantized(mesh: trimesh.Trimesh):
    q = preprocess(mesh.vertices, mesh.faces, drop_duplicate_faces=True)
    return q.vertices, q.faces


def test_box_counts():
    v, f = quantized(trimesh.creation.box())
    edges, counts = M.unique_edges(f, len(v))
    assert len(edges) == 18 and (counts == 2).all()
    assert (edges[:, 0] < edges[:, 1]).all()
    assert M.count_components(edges, len(v)) == 1
    m = M.measure(v, f, trimesh.creation.box().vertices, 12, 0)
    assert m["boundary_edges"] == 0 and m["nonmanifold_edges"] == 0
    assert m["components"] == 1 and m["num_edges"] == 18
    assert m["flat_vertex_share"] == 0.0  # every corner joins three planes
    assert math.isnan(m["decimation_residual"])  # too few faces to decimate
    assert m["genus"] == -1  # topology off by default
    assert set(m) == set(M.METRIC_NAMES)


def test_components_and_boundary():
    a = trimesh.creation.box()
    b = trimesh.creation.box()
    b.apply_translation([3, 0, 0])
    v, f = quantized(trimesh.util.concatenate([a, b]))
    edges, counts = M.unique_edges(f, len(v))
    assert M.count_components(edges, len(v)) == 2
    tri = np.array([[0, 0, 0], [10, 0, 0], [0, 10, 0]])
    e, c = M.unique_edges(np.array([[0, 1, 2]]), 3)
    m = M.measure(tri, np.array([[0, 1, 2]]), tri.astype(float), 1, 0)
    assert m["boundary_edges"] == 3 and (c == 1).all() and len(e) == 3


def test_edge_length_cv_and_valence():
    v = np.array([[0, 0, 0], [2, 0, 0], [1, 2, 0]])
    e, _ = M.unique_edges(np.array([[0, 1, 2]]), 3)
    lengths = np.array([2, math.sqrt(5), math.sqrt(5)])
    assert M.edge_length_cv(v, e) == np.float64(lengths.std() / lengths.mean())
    mean, std, v6 = M.valence_stats(e, 3)
    assert (mean, std, v6) == (2.0, 0.0, 0.0)


def test_flat_vertex_share_on_a_tessellated_plane():
    plane = trimesh.creation.box(extents=[1, 1, 1]).subdivide().subdivide()
    v, f = quantized(plane)
    edges, counts = M.unique_edges(f, len(v))
    share = M.flat_vertex_share(v, f, edges, counts)
    # subdivided faces: every vertex except the 8 corners and the 12 edges' ones is flat
    assert 0.5 < share < 1.0


def test_lattice_share():
    grid = np.stack(np.meshgrid(np.arange(10.0), np.arange(10.0), np.arange(3.0)), -1).reshape(
        -1, 3
    )
    assert M.lattice_share(grid * 0.37 + 5) == 1.0
    rng = np.random.default_rng(0)
    assert M.lattice_share(rng.uniform(0, 1, (500, 3))) == 0.0


def test_closest_point_distance_regions():
    tri = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0]], dtype=float)
    pts = np.array(
        [
            [0.2, 0.2, 0.5],  # above the face
            [-1, -1, 0],  # nearest corner a
            [2, 0, 0],  # corner b
            [0.5, -1, 0],  # edge ab
            [1, 1, 0],  # edge bc
            [0, 0.5, 0],  # on the face
        ]
    )
    d = M.closest_point_distance(pts, np.repeat(tri[None], len(pts), axis=0))
    expect = [0.5, math.sqrt(2), 1.0, 1.0, math.sqrt(0.5), 0.0]
    np.testing.assert_allclose(d, expect, atol=1e-12)
    # brute force against trimesh on random points
    rng = np.random.default_rng(0)
    p = rng.uniform(-1, 2, (200, 3))
    tris = np.repeat(tri[None], 200, 0)
    ref = np.linalg.norm(trimesh.triangles.closest_point(tris, p) - p, axis=1)
    np.testing.assert_allclose(M.closest_point_distance(p, tris), ref, atol=1e-9)


def test_decimation_residual_separates_fine_from_coarse():
    fine = trimesh.creation.icosphere(subdivisions=4)
    v, f = quantized(fine)
    low = M.decimation_residual(v, f, 0.1)
    box = trimesh.creation.box().subdivide().subdivide().subdivide()
    box.vertices += np.random.default_rng(0).normal(0, 0.05, box.vertices.shape)
    bv, bf = quantized(box)
    high = M.decimation_residual(bv, bf, 0.1)
    assert 0 < low < 0.0045 < high


def test_topology_with_pymeshlab():
    v, f = quantized(trimesh.creation.torus(major_radius=1, minor_radius=0.4))
    t = M.topology(v, f)
    assert t == {"nonmanifold_vertices": 0, "genus": 1, "holes": 0}
    m = M.measure(v, f, v.astype(float), len(f), 0, with_topology=True)
    assert m["genus"] == 1
