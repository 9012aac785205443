"""bptdata.quality_local's measures on meshes built to show them (numpy only: the C fast path
of bptdata.quality does not compute them, and measure_quality gives them either way)."""

from __future__ import annotations

import math

import numpy as np
import trimesh

from bptdata.quality_local import LOCAL_NAMES, local_measures
from tests.test_quality import both, decimated_blob, quad_grid
from tests.test_quality_topology import quantized


def boxes(copies: int, extra=None) -> tuple[np.ndarray, np.ndarray]:
    """``copies`` equal boxes side by side (and ``extra``, a mesh, beside them), quantized."""
    parts = [
        trimesh.creation.box(extents=(1, 2, 3)).apply_translation((4 * k, 0, 0))
        for k in range(copies)
    ]
    if extra is not None:
        parts.append(extra.apply_translation((0, 6, 0)))
    return quantized(trimesh.util.concatenate(parts))


def test_icosphere_is_equilateral_and_regular_around_each_vertex():
    m = local_measures(*quantized(trimesh.creation.icosphere(subdivisions=3)))
    assert m["equilateral_share"] > 0.7  # on the 7-bit grid, most of them
    assert m["local_edge_cv"] < 0.1  # every vertex's edges nearly equal
    assert m["edge_repeat_share"] == 1.0  # its twenty faces are copies of one another
    assert m["twin_part_share"] == 0.0  # one part: no twin


def test_decimated_scan_spreads_and_repeats_nothing():
    m = local_measures(*decimated_blob(800))
    assert m["equilateral_share"] < 0.2
    assert m["local_edge_cv"] > 0.2
    assert m["edge_repeat_share"] < 0.9  # short integer vectors repeat by chance, not all
    assert m["twin_part_share"] == 0.0


def test_quad_grid_edges_repeat_and_each_vertex_has_two_lengths():
    v, f = quad_grid(6, 12)
    m = local_measures(v, f)
    assert m["edge_repeat_share"] == 1.0  # sides and diagonals: the same vectors everywhere
    assert m["equilateral_share"] == 0.0  # right isosceles triangles
    # an interior vertex: 4 sides of 12 and 2 diagonals of 12 * sqrt(2)
    s = np.array([12.0] * 4 + [12 * math.sqrt(2)] * 2)
    assert math.isclose(m["local_edge_cv"], s.std() / s.mean(), rel_tol=1e-9)


def test_twin_parts_are_the_copied_ones():
    cyl = trimesh.creation.cylinder(0.5, 2, sections=12)
    v, f = boxes(3, cyl)
    m = local_measures(v, f)
    assert math.isclose(m["twin_part_share"], 36 / (36 + len(cyl.faces)))
    assert local_measures(*boxes(1, cyl))["twin_part_share"] == 0.0


def test_measure_quality_includes_them_and_empty_input_is_nan():
    m = both(*boxes(2))
    assert set(LOCAL_NAMES) <= set(m)
    assert m["twin_part_share"] == 1.0
    empty = local_measures(np.zeros((0, 3)), np.zeros((0, 3), dtype=np.int64))
    assert all(math.isnan(empty[k]) for k in LOCAL_NAMES)
