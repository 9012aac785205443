"""bptdata.quality_parts: a file is scored by the best of its whole and its sizeable parts."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from bptdata.ingest.config import Pipeline
from bptdata.ingest.process import process_file
from bptdata.metrics import measure
from bptdata.quality_model import explain, quality_score
from bptdata.quality_parts import PART_MIN_FACES, add_part_scores, part_metrics, sizeable_parts
from bptdata.quantize import preprocess


def joined(meshes, split: bool = False) -> tuple[np.ndarray, np.ndarray, list[np.ndarray]]:
    """Raw arrays of ``meshes`` side by side, and each mesh's faces in them; ``split``: every
    face with three vertices of its own, as a flat-shaded export writes them."""
    vs, fs, own, off = [], [], [], 0
    for k, m in enumerate(meshes):
        v = np.asarray(m.vertices) + (4.0 * k, 0, 0)
        f = np.asarray(m.faces, dtype=np.int64)
        if split:
            v, f = v[f.reshape(-1)], np.arange(3 * len(f)).reshape(-1, 3)
        vs.append(v)
        fs.append(f + off)
        own.append(f + off)
        off += len(v)
    return np.concatenate(vs), np.concatenate(fs), own


def parts_of(v, f):
    q = preprocess(v, f, 7, True)
    return sizeable_parts(v, f, q.vertices, q.faces, 7)


def as_set(faces) -> set:
    return {tuple(sorted(t)) for t in np.asarray(faces).tolist()}


@pytest.mark.parametrize("split", [False, True])
def test_parts_are_the_sizeable_connected_ones(split):
    big = trimesh.creation.icosphere(subdivisions=2)  # 320 faces
    small = trimesh.creation.icosphere(subdivisions=1)  # 80: over 40 and 10 % of 412
    box = trimesh.creation.box()  # 12: too few to judge alone
    v, f, own = joined([big, small, box], split)
    parts = parts_of(v, f)
    assert sorted(len(p) for p in parts) == [80, 320]
    assert {frozenset(as_set(p)) for p in parts} == {frozenset(as_set(o)) for o in own[:2]}


def test_a_part_under_the_share_is_left_out_and_one_part_has_none():
    big = trimesh.creation.icosphere(subdivisions=3)  # 1280 faces
    small = trimesh.creation.icosphere(subdivisions=1)  # 80 < 10 % of 1360
    v, f, own = joined([big, small])
    (only,) = parts_of(v, f)
    assert as_set(only) == as_set(own[0])
    assert PART_MIN_FACES <= 80 and parts_of(*joined([big])[:2]) == []
    # two parts that quantization welds (within one 7-bit cell) are one part
    touching = trimesh.creation.icosphere(subdivisions=2).apply_translation((2.0, 0, 0))
    v2 = np.concatenate([big.vertices, touching.vertices])
    f2 = np.concatenate([big.faces, touching.faces + len(big.vertices)])
    assert parts_of(v2, f2) == []


def blob_and_kit():
    """A reduced noisy blob (a stand-in scan, 1,500 faces) and a modeller's ring (256 faces)."""
    fs = pytest.importorskip("fast_simplification")
    s = trimesh.creation.icosphere(subdivisions=5)
    rng = np.random.default_rng(0)
    bump = 1 + 0.15 * np.sin(5 * s.vertices[:, [0]]) * np.cos(4 * s.vertices[:, [1]])
    v = s.vertices * (bump + 0.01 * rng.standard_normal((len(s.vertices), 1)))
    dv, df = fs.simplify(v.astype(np.float32), s.faces.astype(np.int32), 1 - 1500 / len(s.faces))
    ring = trimesh.creation.annulus(0.3, 0.6, 0.5, sections=32)
    return trimesh.Trimesh(dv, df, process=False), ring


def test_the_score_is_the_best_parts_and_the_detail_names_it():
    blob, kit = blob_and_kit()
    v, f, own = joined([blob, kit])
    q = preprocess(v, f, 7, True)
    whole = measure(q.vertices, q.faces, v, len(f), q.collapsed)  # scored whole
    m = measure(q.vertices, q.faces, v, len(f), q.collapsed)
    add_part_scores(m, v, f, q.vertices, q.faces, 7)
    parts = [part_metrics(v, p, 7) for p in sizeable_parts(v, f, q.vertices, q.faces, 7)]
    scores = [quality_score(p) for p in parts]
    assert len(parts) >= 2 and m["quality"] == max([whole["quality"], *scores])
    assert m["quality"] > whole["quality"]  # the kit alone looks made, the file whole does not
    best = m["quality_part"]
    assert best["num_faces"] == parts[int(np.argmax(scores))]["num_faces"]
    assert explain(m).startswith(f"its best part ({best['num_faces']} faces) ")
    assert not explain(whole).startswith("its best part")


def test_ingest_scores_a_file_by_its_best_part(tmp_path):
    blob, kit = blob_and_kit()
    v, f, _ = joined([blob, kit])
    path = tmp_path / "scene.obj"
    trimesh.Trimesh(v, f, process=False).export(path)
    out = process_file(str(path), Pipeline(), str(tmp_path))
    m = out.metrics
    q = preprocess(v, f, 7, True)
    whole = measure(q.vertices, q.faces, v, len(f), q.collapsed)["quality"]
    assert m["quality"] > whole and "quality_part" in m
