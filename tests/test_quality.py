"""The quality measures (bptdata.quality) on meshes built to show them, C against numpy, the
shipped model and the decimated_scan filter."""

from __future__ import annotations

import math

import numpy as np
import pytest
import trimesh

from bptdata import quality as Q
from bptdata.ingest.config import FilterConfig
from bptdata.ingest.filters import apply_filters
from bptdata.metrics import add_quality, measure
from bptdata.quality_model import FEATURES, features, load_model, quality_score
from bptdata.quantize import preprocess


def quad_grid(n: int = 10, step: int = 12) -> tuple[np.ndarray, np.ndarray]:
    """A flat n x n grid of squares, each split along the same diagonal, on the 7-bit grid."""
    xs = np.arange(n + 1) * step
    v = np.array([(x, y, 40) for y in xs for x in xs], dtype=np.int16)
    idx = np.arange((n + 1) ** 2).reshape(n + 1, n + 1)
    a, b = idx[:-1, :-1].ravel(), idx[:-1, 1:].ravel()
    c, d = idx[1:, 1:].ravel(), idx[1:, :-1].ravel()
    f = np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)]).astype(np.int32)
    return v, f


def decimated_sphere(faces: int = 800, seed: int = 0):
    """A noisy icosphere (a stand-in scan) reduced by quadric decimation, then quantized."""
    fs = pytest.importorskip("fast_simplification")
    s = trimesh.creation.icosphere(subdivisions=5)
    rng = np.random.default_rng(seed)
    v = s.vertices * (1 + 0.01 * rng.standard_normal((len(s.vertices), 1)))
    dv, df = fs.simplify(v.astype(np.float32), s.faces.astype(np.int32), 1 - faces / len(s.faces))
    q = preprocess(dv, df)
    return q.vertices, q.faces


def mirrored(v: np.ndarray, f: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The faces left of x = 64 and their mirror image x -> 127 - x (orientation flipped)."""
    keep = (v[f, 0] < 64).all(axis=1)
    f = f[keep]
    used = np.unique(f)
    remap = np.full(len(v), -1)
    remap[used] = np.arange(len(used))
    half = v[used].astype(np.int16)
    image = half.copy()
    image[:, 0] = 127 - image[:, 0]
    fh = remap[f]
    return np.concatenate([half, image]), np.concatenate([fh, fh[:, ::-1] + len(half)]).astype(
        np.int32
    )


def both(v, f) -> dict:
    """numpy's measures, after checking that C gives the same (NaN equal to NaN)."""
    ref = Q.measure_quality_numpy(v, f)
    if Q._quality is not None:
        fast = Q.measure_quality(v, f)
        assert set(fast) == set(ref) == set(Q.MEASURE_NAMES)
        for k in ref:
            assert fast[k] == ref[k] or (math.isnan(fast[k]) and math.isnan(ref[k])), k
    return ref


def test_planar_quad_grid():
    m = both(*quad_grid())
    assert m["corner_mode_share"] == 1.0
    assert m["coplanar_pair_share"] == 1.0  # every interior edge splits a flat quad
    assert m["quad_pair_share"] == 1.0
    assert m["right_angle_share"] == 1.0
    assert m["axis_normal_share"] == 1.0
    assert m["mirror_share"] == 1.0
    assert m["ring_share"] == 1.0  # every vertex on one of the grid's planes
    assert m["sliver_share"] == 0.0
    assert m["valence_regular_share"] == 1.0  # interior vertices of valence 6
    assert m["crease_share"] == 0.0 and m["smooth_share"] == 0.0
    assert math.isnan(m["concave_share"])  # nothing bends


def test_box_creases_are_convex():
    box = trimesh.creation.box(extents=(1, 2, 3))
    q = preprocess(box.vertices, box.faces)
    m = both(q.vertices, q.faces)
    assert m["crease_share"] == pytest.approx(12 / 18)  # the 12 edges; 6 face diagonals flat
    assert m["concave_share"] == 0.0
    assert m["quad_pair_share"] == 1.0


def test_decimated_noisy_sphere():
    v, f = decimated_sphere()
    m = both(v, f)
    assert m["coplanar_pair_share"] < 0.05  # the decimator leaves no exact planes
    assert m["quad_pair_share"] < 0.05
    assert m["right_angle_share"] < 0.15
    assert m["mirror_share"] < 0.2
    assert m["smooth_share"] > 0.5  # bends spread over 2..40 degrees
    assert m["corner_mode_share"] < 0.3  # corner angles spread too (the grid's: all 45 or 90)
    assert m["ring_share"] < 0.2
    assert m["axis_normal_share"] < 0.05


def test_mirrored_model():
    v, f = decimated_sphere()
    assert both(v, f)["mirror_share"] < 0.2
    mv, mf = mirrored(v, f)
    assert both(mv, mf)["mirror_share"] == 1.0


def test_c_equals_numpy_on_irregular_input():
    rng = np.random.default_rng(3)
    for _ in range(20):
        nv = int(rng.integers(4, 60))
        v = rng.integers(0, 128, (nv, 3)).astype(np.int16)
        f = rng.integers(0, nv, (int(rng.integers(1, 120)), 3)).astype(np.int32)
        f = np.concatenate([f, f[: len(f) // 3]])  # repeated faces: edges of 3+ faces
        v[: nv // 4] = v[0]  # coincident vertices: zero-area faces, zero-length edges
        both(v, f)


def decimated_blob(faces: int = 800):
    """A bumpy, stretched, noisy icosphere (a stand-in scan) reduced by quadric decimation."""
    fs = pytest.importorskip("fast_simplification")
    s = trimesh.creation.icosphere(subdivisions=5)
    rng = np.random.default_rng(0)
    bump = 1 + 0.15 * np.sin(5 * s.vertices[:, [0]]) * np.cos(4 * s.vertices[:, [1]])
    v = s.vertices * (bump + 0.01 * rng.standard_normal((len(s.vertices), 1)))
    v[:, 2] *= 1.6
    dv, df = fs.simplify(v.astype(np.float32), s.faces.astype(np.int32), 1 - faces / len(s.faces))
    q = preprocess(dv, df)
    return q.vertices, q.faces


def modeller_kit() -> tuple[np.ndarray, np.ndarray]:
    """A modeller's kit, quantized: boxes and cylinders, flat faces, right angles, mirror halves."""
    parts = [
        trimesh.creation.box(extents=(1, 0.5, 2)).apply_translation((3 * (k % 6), 3 * (k // 6), 0))
        for k in range(24)
    ] + [
        trimesh.creation.cylinder(0.5, 2, sections=16).apply_translation((k, -3, 0))
        for k in range(4)
    ]
    kit = trimesh.util.concatenate(parts)
    q = preprocess(np.asarray(kit.vertices), np.asarray(kit.faces))
    return q.vertices, q.faces


def test_model_scores_and_shape():
    model = load_model()
    assert model["features"] == FEATURES
    assert len(model["roots"]) > 1 and max(model["feature"]) < len(FEATURES)
    kv, kf = modeller_kit()
    grid = measure(kv, kf, kv.astype(float), len(kf), 0)
    v, f = decimated_blob()
    blob = measure(v, f, v.astype(float), len(f), 0)
    assert 0.0 <= blob["quality"] < FilterConfig().min_quality < grid["quality"] <= 1.0
    nv = len(v)
    assert quality_score({**blob, "num_faces": len(f), "num_vertices": nv}) == pytest.approx(
        blob["quality"]
    )
    sphere = measure(*decimated_sphere(), decimated_sphere()[0].astype(float), 800, 0)
    assert all(math.isfinite(x) or math.isnan(x) for x in features({**sphere, "num_faces": 1}))


def test_decimated_scan_filter_reports_what_fired():
    v, f = decimated_blob()
    m = {
        **measure(v, f, v.astype(float), len(f), 0),
        "num_faces": len(f),
        "num_vertices": len(v),
    }
    cfg = FilterConfig(rules=("decimated_scan",))
    reason, detail = apply_filters(m, cfg)
    assert reason == "decimated_scan"
    assert (
        "quality=" in detail
        and f"min_quality={FilterConfig().min_quality}" in detail
        and "lowest: " in detail
    )
    assert apply_filters({**m, "num_faces": 100}, cfg) is None  # under quality_min_faces


def test_quality_measured_only_where_needed():
    v, f = modeller_kit()
    m = {**measure(v, f, v.astype(float), len(f), 0, quality=False), "num_faces": len(f)}
    assert "quality" not in m
    calls = []
    cfg = FilterConfig(rules=("too_few_faces", "decimated_scan"))
    reject_first = FilterConfig(rules=("too_few_faces",), min_faces=10**6)
    assert apply_filters(dict(m), reject_first, lambda: calls.append(1))[0] == "too_few_faces"
    assert calls == []  # rejected by a cheaper rule: never measured

    def add():
        calls.append(1)
        add_quality(m, v, f)

    assert apply_filters(m, cfg, add) is None
    assert calls == [1] and 0.0 <= m["quality"] <= 1.0  # measured once, before decimated_scan
    kept = {**measure(v, f, v.astype(float), len(f), 0, quality=False), "num_faces": len(f)}
    apply_filters(kept, FilterConfig(rules=()), lambda: add_quality(kept, v, f))
    assert kept["quality"] == m["quality"]  # a kept row always carries them
