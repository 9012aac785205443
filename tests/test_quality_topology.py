"""bptdata.quality_topology's measures and bptdata.meshgraph's parts, on meshes built to show
them; the C fast path of bptdata.quality returns the same values as numpy (test_quality.py)."""

from __future__ import annotations

import math

import numpy as np
import trimesh

from bptdata.meshgraph import component_roots, count_components, interior_pairs, unique_edges
from bptdata.quality_topology import longest_edges, topology_measures
from bptdata.quantize import preprocess
from tests.test_quality import both, quad_grid


def quantized(mesh: trimesh.Trimesh) -> tuple[np.ndarray, np.ndarray]:
    q = preprocess(np.asarray(mesh.vertices), np.asarray(mesh.faces))
    return q.vertices, q.faces


def two_grids(step_a: int, step_b: int) -> tuple[np.ndarray, np.ndarray]:
    """Two flat quad grids apart: each uniform, of squares of different sizes."""
    va, fa = quad_grid(4, step_a)
    vb, fb = quad_grid(4, step_b)
    vb = vb.copy()
    vb[:, 2] = 100
    return np.concatenate([va, vb]), np.concatenate([fa, fb + len(va)]).astype(np.int32)


def test_quad_grid_is_all_quads_without_poles():
    m = both(*quad_grid())
    assert m["quad_match_share"] == 1.0  # every diagonal is both faces' longest edge
    assert m["quad_regular_share"] == 1.0  # interior vertices: 4 quad edges each
    assert m["pole_share"] == 0.0
    assert m["part_area_cv"] == 0.0
    assert m["log_closed_parts"] == 0.0  # one open sheet


def test_box_corners_are_poles_and_the_box_is_closed():
    m = topology_measures(*quantized(trimesh.creation.box()))
    assert m["quad_match_share"] == 1.0
    assert m["pole_share"] == 1.0  # every corner has 3 quad edges
    assert m["quad_regular_share"] == 0.0
    assert m["log_closed_parts"] == math.log10(2)


def test_closed_parts_are_counted():
    a = trimesh.creation.box()
    b = trimesh.creation.box()
    b.apply_translation([3, 0, 0])
    c = trimesh.creation.icosphere(subdivisions=1)
    c.apply_translation([0, 3, 0])
    m = topology_measures(*quantized(trimesh.util.concatenate([a, b, c])))
    assert m["log_closed_parts"] == math.log10(4)


def test_triangle_meshes_pair_by_chance_only():
    grid = topology_measures(*quad_grid())
    sphere = topology_measures(*quantized(trimesh.creation.icosphere(subdivisions=3)))
    assert sphere["quad_match_share"] < 0.7 < grid["quad_match_share"]
    assert sphere["quad_regular_share"] < 0.5 < grid["quad_regular_share"]


def test_spreads_are_taken_per_part():
    v, f = two_grids(6, 12)
    m = topology_measures(v, f)
    assert m["part_area_cv"] == 0.0  # each part uniform, though the two differ
    p = v[f].astype(float)
    area = np.linalg.norm(np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]), axis=1)
    assert area.std() / area.mean() > 0.5  # taken over the whole mesh it would not be 0


def test_longest_edges_strict_only():
    v = np.array([[0, 0, 0], [4, 0, 0], [2, 10, 0]], dtype=np.int16)  # two longest sides tie
    j, strict = longest_edges(v.astype(float), np.array([[0, 1, 2]]))
    assert not strict[0]
    v = np.array([[0, 0, 0], [10, 0, 0], [0, 4, 0]], dtype=np.int16)
    j, strict = longest_edges(v.astype(float), np.array([[0, 1, 2]]))
    assert strict[0] and j[0] == 1  # the edge from corner 1 to 2 is the hypotenuse


def test_component_roots_name_parts_by_their_smallest_vertex():
    f = np.array([[0, 1, 2], [3, 4, 5], [5, 6, 3]])
    edges, _ = unique_edges(f, 7)
    assert component_roots(edges, 7).tolist() == [0, 0, 0, 3, 3, 3, 3]
    assert count_components(edges, 7) == 2
    f1, f2, _, _ = interior_pairs(f, 7)
    assert sorted(zip(f1.tolist(), f2.tolist())) == [(1, 2)]  # the one shared edge 3-5
