"""The demo corpus: what it writes loads (or fails to load) as its labels say."""

from __future__ import annotations

import csv

import numpy as np
import pytest
import trimesh

from bptdata.demo import BUILDERS, generate_corpus, lattice_surface, noisy_scan
from bptdata.io.load import LoadError, load_mesh
from bptdata.quantize import preprocess


@pytest.fixture(scope="module")
def corpus(tmp_path_factory):
    return generate_corpus(tmp_path_factory.mktemp("demo") / "corpus", seed=0)


def _edge_cv(v: np.ndarray, f: np.ndarray) -> float:
    e = np.linalg.norm(v[f[:, [1, 2, 0]]] - v[f], axis=-1).ravel()
    return float(e.std() / e.mean())


def test_corpus_files_and_labels(corpus):
    labels = corpus.labels()
    assert len(corpus.artist) == 33 and len(corpus.scan) == 6 and len(corpus.broken) == 4
    assert len(corpus.duplicate) == 1
    files = sorted(str(p.relative_to(corpus.root)) for p in corpus.root.rglob("*") if p.is_file())
    assert files == sorted([*labels, "labels.csv"])
    with open(corpus.root / "labels.csv", newline="") as fh:
        assert {r["path"]: r["kind"] for r in csv.DictReader(fh)} == labels
    exts = {p.rsplit(".", 1)[1] for p in corpus.artist}
    assert exts == {"glb", "obj"}
    kinds = {p.split("/")[1].split("-")[0] for p in corpus.artist}
    assert kinds == set(BUILDERS)


def test_artist_assets_load_and_glb_scenes_have_nodes(corpus):
    sizes = set()
    for rel in corpus.artist:
        raw = load_mesh(corpus.root / rel)
        q = preprocess(raw.vertices, raw.faces)
        assert 40 <= len(q.faces) <= 2000, rel
        sizes.add((len(q.faces), len(q.vertices)))
        # artist meshes mix long and short edges; scans do not
        assert _edge_cv(raw.vertices, raw.faces) > 0.3, rel
        if rel.endswith(".glb"):
            scene = trimesh.load(corpus.root / rel, process=False)
            assert isinstance(scene, trimesh.Scene) and len(scene.graph.nodes_geometry) >= 2
    assert len(sizes) >= 20  # seeds vary the assets, not just their names


def test_duplicate_has_the_same_bytes(corpus):
    dup = corpus.duplicate[0]
    original = "artist/" + dup.rsplit("/", 1)[1]
    assert (corpus.root / dup).read_bytes() == (corpus.root / original).read_bytes()


def test_scan_like_meshes_are_dense_and_uniform(corpus):
    for rel in corpus.scan:
        raw = load_mesh(corpus.root / rel)
        assert len(raw.faces) >= 8000, rel
        assert _edge_cv(raw.vertices, raw.faces) < 0.25, rel


def test_lattice_surface_is_closed_and_on_the_lattice():
    m = lattice_surface(3, grid=24)
    assert m.is_watertight and m.is_winding_consistent and m.volume > 0  # outward-facing
    assert np.allclose(m.vertices * 24, np.round(m.vertices * 24))


def test_noisy_scan_is_closed_and_dense():
    m = noisy_scan(1, subdivisions=4)
    assert len(m.faces) == 5120 and m.is_watertight and m.volume > 0


def test_broken_files_fail_to_load_with_a_reason(corpus):
    for rel in corpus.broken:
        with pytest.raises(LoadError) as info:
            load_mesh(corpus.root / rel)
        assert info.value.reason and rel.rsplit("/", 1)[1] in str(info.value)


def test_same_seed_same_bytes_other_seed_other_shapes(tmp_path, corpus):
    again = generate_corpus(tmp_path / "again", seed=0)
    other = generate_corpus(tmp_path / "other", seed=1)
    for rel in corpus.labels():
        assert (again.root / rel).read_bytes() == (corpus.root / rel).read_bytes(), rel
    changed = [
        rel
        for rel in corpus.artist + corpus.scan
        if (other.root / rel).read_bytes() != (corpus.root / rel).read_bytes()
    ]
    assert len(changed) == len(corpus.artist) + len(corpus.scan)


def test_ingest_default_preset_sorts_the_demo_corpus(corpus, tmp_path):
    """Every artist-like asset kept or a near-duplicate of a kept one (one of each kind kept),
    every scan-like and broken file rejected, the copy deduped."""
    ingest = pytest.importorskip("bptdata.ingest.stage")
    import pyarrow.parquet as pq

    from bptdata.dataset import iter_records

    manifest = ingest.ingest([corpus.root], tmp_path / "meshes", workers=2)
    kept = {r["source"] for r in iter_records(tmp_path / "meshes", columns=["source"])}
    rejects = pq.read_table(tmp_path / "meshes" / "rejects" / "rejects.parquet").to_pylist()
    reason = {r["source"]: r["reason"] for r in rejects}
    # a builder's seeds vary proportions, and some variants come out within the near-duplicate
    # tolerance of another: where a preset rejects them they name a kept asset of their kind
    near = {rel for rel in corpus.artist if reason.get(rel) == "near_duplicate"}
    assert kept == set(corpus.artist) - near
    details = {r["source"]: r["detail"] for r in rejects}
    for rel in near:
        of = details[rel].split("near-duplicate of ", 1)[1].split(" (kept)")[0]
        assert of in kept and of.split("/")[1].split("-")[0] == rel.split("/")[1].split("-")[0]
    assert {p.split("/")[1].split("-")[0] for p in kept} == set(BUILDERS)
    for rel in corpus.scan:
        assert reason[rel] in {"dense_uniform", "mc_lattice", "noisy_surface", "overtessellated"}
    assert reason[corpus.duplicate[0]] == "duplicate"
    assert all(reason[rel] for rel in corpus.broken)
    assert manifest["counts"]["discovered"] == len(corpus.labels()) + 1  # + labels.csv


@pytest.mark.slow
def test_run_demo_runs_every_stage(tmp_path):
    """The demo end to end (2 training steps, few points, short samples): every stage writes."""
    import json

    from bptdata.demo import render_results, run_demo

    out = tmp_path / "demo"
    lines: list[str] = []
    results = run_demo(out, train_steps=2, num_points=2048, max_tokens=200, log=lines.append)
    table = render_results(results)
    stages = [r.stage for r in results]
    assert stages[:5] == ["corpus", "ingest", "stats (meshes)", "tokenize", "stats (train)"]
    assert all(r.ran for r in results[:5]), table
    assert (out / "meshes" / "manifest.json").exists()
    assert (out / "train" / "manifest.json").exists()
    assert (out / "report-meshes" / "index.html").exists()
    assert (out / "report-train" / "index.html").exists()
    assert sum(line.startswith("[demo]") for line in lines) == len(results)
    try:
        import torch  # noqa: F401
    except ImportError:
        assert "skipped" in table
        return
    assert stages[5:] == ["train", "sample", "eval"] and all(r.ran for r in results), table
    assert sorted(p.name for p in (out / "samples").glob("*.obj")) == [
        "chair-00.obj",
        "table-01.obj",
    ]
    ev = json.loads((out / "eval.json").read_text())
    assert ev["evaluated"] == 2 and ev["failed"] == 0
    assert json.loads((out / "DEMO.json").read_text())["outputs"] == [
        "corpus",
        "eval.json",
        "meshes",
        "report-meshes",
        "report-train",
        "run",
        "samples",
        "train",
    ]


def test_demo_refuses_a_folder_it_did_not_write(tmp_path):
    from click.testing import CliRunner

    from bptdata.cli import main

    (tmp_path / "precious.txt").write_text("keep me")
    res = CliRunner().invoke(main, ["demo", "--out", str(tmp_path)])
    assert res.exit_code != 0 and "not written by bptdata demo" in res.output
    assert (tmp_path / "precious.txt").read_text() == "keep me"


def test_demo_replaces_its_own_earlier_outputs(tmp_path):
    import json

    from bptdata.demo.run import DEMO_MARKER, _clear_previous

    (tmp_path / "meshes").mkdir()
    (tmp_path / "meshes" / "x").write_text("old")
    (tmp_path / "mine.txt").write_text("not the demo's")
    (tmp_path / DEMO_MARKER).write_text(json.dumps({"outputs": ["meshes"]}))
    _clear_previous(tmp_path)
    assert not (tmp_path / "meshes").exists() and (tmp_path / "mine.txt").exists()
