"""Each filter rule fires on a mesh made to trigger it, and on no clean artist mesh."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
import trimesh

from bptdata.ingest import filters
from bptdata.ingest.config import FilterConfig
from bptdata.ingest.filters import RULES, apply_filters
from bptdata.io.load import load_mesh
from bptdata.metrics import measure
from bptdata.quality_parts import add_part_scores
from bptdata.quantize import preprocess

from ..conftest import CORPUS, corpus_labels, need_shared
from ..test_quality import decimated_blob, modeller_kit

CFG = FilterConfig()  # the default preset's thresholds


def metrics_of(vertices, faces, raw_vertices=None) -> dict:
    """Quantize like ingest does and measure (the score over the mesh's parts too, as ingest's);
    ``raw_vertices`` overrides the lattice input."""
    vertices = np.asarray(vertices, dtype=np.float64)
    q = preprocess(vertices, faces, drop_duplicate_faces=True)
    dup = len(faces) - q.collapsed - len(q.faces)
    m = measure(
        q.vertices,
        q.faces,
        vertices if raw_vertices is None else raw_vertices,
        len(faces),
        q.collapsed,
        duplicate_faces=dup,
    )
    if raw_vertices is None:
        add_part_scores(m, vertices, faces, q.vertices, q.faces, 7)
    m["num_faces"], m["num_vertices"] = len(q.faces), len(q.vertices)
    return m


def test_too_few_faces():
    m = metrics_of([[0, 0, 0], [1, 0, 0], [0, 1, 0]], [[0, 1, 2]])
    assert filters.too_few_faces(m, CFG) == "too_few_faces"


def test_quantization_collapse():
    big = trimesh.creation.box()
    rng = np.random.default_rng(0)
    # 100 specks a thousandth of the box wide: all degenerate at 7 bits
    specks = rng.uniform(-0.5, 0.5, (100, 1, 3)) + rng.uniform(0, 1e-3, (100, 3, 3))
    v = np.concatenate([big.vertices, specks.reshape(-1, 3)])
    f = np.concatenate([big.faces, 8 + np.arange(300).reshape(-1, 3)])
    m = metrics_of(v, f)
    assert m["collapsed_share"] > CFG.max_collapsed_share
    assert filters.quantization_collapse(m, CFG) == "quantization_collapse"


def test_nonmanifold():
    # every triangle of 6 points: each edge is shared by 4 faces
    pts = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1], [1, 1, 1], [1, 0.3, 0.6]])
    f = np.array(list(itertools.combinations(range(6), 3)))
    m = metrics_of(pts, f)
    assert m["nonmanifold_edge_share"] == 1.0
    assert filters.nonmanifold(m, CFG) == "nonmanifold"


def test_too_many_parts():
    # 14^3 separate tetrahedra on a 9-unit grid (they stay apart at 7 bits)
    corner = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]], dtype=np.float64)
    tet = np.array([[0, 1, 2], [0, 1, 3], [0, 2, 3], [1, 2, 3]])
    origins = np.array(list(itertools.product(range(14), repeat=3)), dtype=np.float64) * 9
    v = (origins[:, None, :] + corner[None] * 2).reshape(-1, 3)
    f = (tet[None] + 4 * np.arange(len(origins))[:, None, None]).reshape(-1, 3)
    m = metrics_of(v, f)
    assert m["components"] == 14**3
    assert filters.too_many_parts(m, CFG) == "too_many_parts"


def test_dense_uniform():
    sphere = trimesh.creation.icosphere(subdivisions=4)  # 5120 near-equal triangles
    m = metrics_of(sphere.vertices, sphere.faces)
    assert filters.dense_uniform(m, CFG) == "dense_uniform"


def test_mc_lattice():
    # a height field sampled on a regular grid: x and y of every vertex on the lattice
    n = 40
    x, y = np.meshgrid(np.arange(n), np.arange(n), indexing="ij")
    z = np.sin(x / 5.0) * np.cos(y / 7.0) * 4
    v = np.stack([x.ravel(), y.ravel(), z.ravel()], axis=1).astype(np.float64)
    idx = np.arange(n * n).reshape(n, n)
    a, b, c, d = (
        idx[:-1, :-1].ravel(),
        idx[1:, :-1].ravel(),
        idx[:-1, 1:].ravel(),
        idx[1:, 1:].ravel(),
    )
    f = np.concatenate([np.stack([a, b, d], 1), np.stack([a, d, c], 1)])
    m = metrics_of(v, f)
    assert m["lattice_share"] > 0.9
    assert filters.mc_lattice(m, CFG) == "mc_lattice"
    jitter = v + np.random.default_rng(1).uniform(-0.3, 0.3, v.shape)
    assert filters.mc_lattice(metrics_of(jitter, f), CFG) is None


def test_overtessellated():
    # a smooth, finely and evenly tessellated surface loses nothing to decimation
    torus = trimesh.creation.torus(
        major_radius=1.0, minor_radius=0.4, major_sections=96, minor_sections=48
    )
    m = metrics_of(torus.vertices, torus.faces)
    assert m["decimation_residual"] < CFG.min_decimation_residual
    assert filters.overtessellated(m, CFG) == "overtessellated"


def test_decimated_scan():
    # a bumpy, stretched, noisy sphere (a stand-in scan) reduced by quadric decimation
    dv, df = decimated_blob(800)
    m = metrics_of(dv.astype(np.float64), df)
    assert m["quality"] < CFG.min_quality
    assert filters.decimated_scan(m, CFG) == "decimated_scan"
    m = metrics_of(*modeller_kit())  # boxes and cylinders: flat faces, right angles, mirrors
    assert m["num_faces"] >= CFG.quality_min_faces
    assert filters.decimated_scan(m, CFG) is None


def test_apply_filters_reports_the_first_rule_and_its_numbers():
    sphere = trimesh.creation.icosphere(subdivisions=4)
    reason, detail = apply_filters(metrics_of(sphere.vertices, sphere.faces), CFG)
    assert reason == "dense_uniform"
    assert "edge_length_cv=" in detail and "dense_max_edge_cv=0.4" in detail
    assert apply_filters({"num_faces": 1}, FilterConfig(rules=())) is None


def test_every_rule_is_tested():
    tested = {name.removeprefix("test_") for name in globals() if name.startswith("test_")}
    assert set(RULES) <= tested


@pytest.fixture(scope="module")
def artist_metrics():
    need_shared()
    paths = sorted(p for p, k in corpus_labels().items() if k == "artist")
    out = {}
    for p in paths:  # the whole artist corpus
        raw = load_mesh(CORPUS / p)
        out[p] = metrics_of(raw.vertices, raw.faces)
    return out


#: the artist meshes the default thresholds reject (documented in docs/pipeline.md, "Filters"),
#: each with its reason
KNOWN_LOSSES = {
    # decimated_scan: one smooth, irregular shell of 628 faces, mirror- and ring-free, with a
    # decimator's edge spread: as a decimated scan of a mountain would be (quality just under
    # the cut with the shipped model; 0.003 held out)
    "artist/quaternius-more/real_time_strategy_pack__MountainLarge_Single.glb",
}


@pytest.mark.parametrize("rule", list(RULES))
def test_rule_quiet_on_clean_artist_meshes(rule, artist_metrics):
    fn, _ = RULES[rule]
    fired = [p for p, m in artist_metrics.items() if p not in KNOWN_LOSSES and fn(m, CFG)]
    assert fired == []
    assert len(artist_metrics) == sum(k == "artist" for k in corpus_labels().values())
