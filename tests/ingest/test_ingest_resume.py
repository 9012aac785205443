"""Ingest is deterministic: 1 and 2 workers, and a SIGKILLed run resumed, give the same bytes."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from bptdata.dataset import DatasetError, iter_records, read_rejects
from bptdata.ingest.stage import ingest

from ..conftest import CORPUS, ROOT, need_shared

PIPELINE = """
name = "small-units"
[discover]
files_per_unit = 2
"""


@pytest.fixture(scope="module")
def small_input(tmp_path_factory):
    """A folder of real assets with duplicates (the coins) and a few files that get rejected."""
    need_shared()
    base = tmp_path_factory.mktemp("resume")
    src = base / "assets"
    shutil.copytree(CORPUS / "artist" / "kenney-platformer-kit", src / "kit")
    (src / "edge").mkdir()
    for name in ["empty.obj", "tet.ply", "polygonfaces.obj", "rabbit.obj", "rabbit.mtl"]:
        shutil.copy(CORPUS / "edge" / "trimesh" / name, src / "edge" / name)
    pipe = base / "small-units.toml"
    pipe.write_text(PIPELINE)
    reference = base / "reference"
    ingest([src], reference, pipe, workers=1)
    return src, pipe, reference


def run_in_order(monkeypatch, order: list[int]) -> None:
    """Make ingest run its units in ``order`` (unit indices), whatever the worker count."""
    import bptdata.ingest.stage as S

    monkeypatch.setattr(
        S,
        "_schedule",
        lambda todo, roots, workers: sorted(todo, key=lambda u: order.index(u.index)),
    )


def dataset_bytes(out: Path) -> dict[str, bytes]:
    """Every final file of a dataset folder (shards, rejects, manifest) by name."""
    files = sorted(out.glob("data/shard-*.parquet")) + [
        out / "rejects" / "rejects.parquet",
        out / "manifest.json",
    ]
    return {p.name: p.read_bytes() for p in files}


def test_reference_run_is_complete(small_input):
    src, _, reference = small_input
    files = dataset_bytes(reference)
    assert len([n for n in files if n.startswith("shard-")]) > 10
    m = json.loads(files["manifest.json"])
    assert m["counts"]["reasons"]["duplicate"] >= 2
    assert m["counts"]["discovered"] == sum(len(f) for _, _, f in os.walk(src))


def test_two_workers_same_bytes(small_input, tmp_path):
    src, pipe, reference = small_input
    ingest([src], tmp_path / "w2", pipe, workers=2)
    assert dataset_bytes(tmp_path / "w2") == dataset_bytes(reference)


def test_rerun_skips_and_keeps_bytes(small_input, tmp_path):
    src, pipe, reference = small_input
    out = tmp_path / "again"
    shutil.copytree(reference, out)
    before = {p: p.stat().st_mtime_ns for p in out.glob("data/shard-*.parquet")}
    m = ingest([src], out, pipe, workers=1)
    assert m["timings"]["wall_s"]["units"] < 5
    assert {p: p.stat().st_mtime_ns for p in out.glob("data/shard-*.parquet")} == before
    assert dataset_bytes(out) == dataset_bytes(reference)


def test_other_config_refused(small_input, tmp_path):
    src, pipe, reference = small_input
    out = tmp_path / "other"
    shutil.copytree(reference, out)
    with pytest.raises(DatasetError, match="another configuration"):
        ingest([src], out, "default", workers=1)


def test_run_of_another_shard_layout_refused(small_input, tmp_path):
    """A folder a bptdata with other shard columns began (e.g. before ``root``) is not resumed:
    its units would mix two layouts."""
    src, pipe, reference = small_input
    out = tmp_path / "older"
    shutil.copytree(reference, out)
    fp = out / "_units" / "run.json"
    run = json.loads(fp.read_text())
    run["columns"] = [c for c in run["columns"] if c != "root"]
    fp.write_text(json.dumps(run))
    with pytest.raises(DatasetError, match="another configuration"):
        ingest([src], out, pipe, workers=1)


@pytest.mark.slow
def test_sigkill_midway_then_resume(small_input, tmp_path):
    src, pipe, reference = small_input
    out = tmp_path / "killed"
    code = (
        "import sys; from bptdata.ingest.stage import ingest; "
        "ingest([sys.argv[1]], sys.argv[2], sys.argv[3], workers=1)"
    )
    proc = subprocess.Popen(
        [sys.executable, "-c", code, str(src), str(out), str(pipe)],
        cwd=ROOT,
        start_new_session=True,
        stderr=subprocess.DEVNULL,
    )
    markers = out / "_stage" / "_units"
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:
        if markers.is_dir() and len(list(markers.glob("[0-9]*.json"))) >= 3:
            break
        time.sleep(0.005)
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    assert not (out / "manifest.json").exists(), "the run finished before it was killed"
    done = len(list(markers.glob("[0-9]*.json")))
    assert 3 <= done < 30
    # resume with another worker count: same bytes as the uninterrupted run
    ingest([src], out, pipe, workers=2)
    assert dataset_bytes(out) == dataset_bytes(reference)


def test_duplicates_inside_and_across_units(tmp_path):
    """Units of 2: a.obj | b.obj c.obj | d.obj e.obj, where a = c = d and b = e.

    c repeats a (an earlier unit), d repeats c inside its unit: both must name a, the first in
    discovery order, whatever the worker count; e repeats b, across units.
    """
    import trimesh

    src = tmp_path / "in"
    src.mkdir()
    x, y = trimesh.creation.box(extents=[1, 2, 3]), trimesh.creation.icosphere(1)
    for name, mesh in [("a", x), ("b", y), ("c", x), ("d", x), ("e", y)]:
        mesh.export(src / f"{name}.obj")
    pipe = tmp_path / "p.toml"
    pipe.write_text(PIPELINE)
    runs = {}
    for w in (1, 2):
        m = ingest([src], tmp_path / f"out{w}", pipe, workers=w)
        assert m["counts"] == {
            "discovered": 5,
            "kept": 2,
            "rejected": 3,
            "reasons": {"duplicate": 3},
        }
        rej = {r["source"]: r for r in read_rejects(tmp_path / f"out{w}").to_pylist()}
        assert rej["c.obj"]["detail"] == "same quantized mesh as a.obj (kept)"
        assert rej["d.obj"]["detail"] == "same quantized mesh as a.obj (kept)"
        assert rej["e.obj"]["detail"] == "same quantized mesh as b.obj (kept)"
        assert {r["stage"] for r in rej.values()} == {"dedup"}
        kept = [r["source"] for r in iter_records(tmp_path / f"out{w}", ["source"])]
        assert kept == ["a.obj", "b.obj"]
        runs[w] = dataset_bytes(tmp_path / f"out{w}")
    assert runs[1] == runs[2]


def test_two_roots_holding_the_same_paths(tmp_path):
    """Two SRCs with the same relative paths: rows and rejects say which root (``root``, an
    index into the manifest's inputs), a duplicate's detail names the input of the copy kept,
    and so do a report's re-load and the training rows made from the dataset."""
    import numpy as np
    import trimesh

    from bptdata.quantize import preprocess
    from bptdata.stats.lookup import find_reject_geometry
    from bptdata.tokenize import tokenize_dataset

    x, y = trimesh.creation.box(extents=[1, 2, 3]), trimesh.creation.icosphere(1)
    z = trimesh.creation.torus(1.0, 0.35, 24, 12)
    roots = [tmp_path / "in0", tmp_path / "in1"]
    for root, meshes in zip(roots, [[("a", x), ("b", y)], [("a", y), ("c", z)]]):
        root.mkdir()
        for name, mesh in meshes:
            mesh.export(root / f"{name}.obj")
        (root / "bad.obj").write_text("v 0 0 0\nf 1 1\n")
    # in0/a in0/b | in0/bad in1/a | in1/bad in1/c with units of 2; one unit of 16 after
    for per_unit in (2, 16):
        pipe = tmp_path / f"p{per_unit}.toml"
        pipe.write_text(PIPELINE.replace("files_per_unit = 2", f"files_per_unit = {per_unit}"))
        runs = {}
        for w in (1, 2):
            out = tmp_path / f"out{per_unit}-{w}"
            m = ingest(roots, out, pipe, workers=w)
            assert m["inputs"] == [str(r) for r in roots]
            kept = [(r["source"], r["root"]) for r in iter_records(out, ["source", "root"])]
            assert kept == [("a.obj", 0), ("b.obj", 0), ("c.obj", 1)]
            rej = {(r["source"], r["root"]): r for r in read_rejects(out).to_pylist()}
            assert set(rej) == {("bad.obj", 0), ("bad.obj", 1), ("a.obj", 1)}
            assert rej[("a.obj", 1)]["detail"] == "same quantized mesh as b.obj in input 0 (kept)"
            assert rej[("bad.obj", 0)]["reason"] == rej[("bad.obj", 1)]["reason"]
            runs[w] = dataset_bytes(out)
        assert runs[1] == runs[2]
    # the report re-loads a reject from its own root: in1/a.obj is the sphere, not in0's box
    for root, mesh in ((1, y), (0, x)):
        v, f = find_reject_geometry(out, "a.obj", "dedup", root)
        q = preprocess(mesh.vertices, mesh.faces)
        assert np.array_equal(v, q.vertices) and np.array_equal(f, q.faces)
    assert find_reject_geometry(out, "a.obj", "dedup", 2)[1] == "the manifest names no input 2"
    train = tmp_path / "train"
    tokenize_dataset(out, train, num_points=16)
    rows = [(r["source"], r["root"]) for r in iter_records(train, ["source", "root"])]
    assert rows == [("a.obj", 0), ("b.obj", 0), ("c.obj", 1)]
    # the report's captions say which input a sample is from
    from bptdata.stats import compute_stats
    from bptdata.stats.report import write_report

    page = write_report(compute_stats(out, compare=False), tmp_path / "report").read_text()
    assert "c.obj (input 1)<br>" in page and "a.obj (input 1)<br>dedup: " in page


def test_the_commit_finds_copies_whatever_order_the_units_ran_in(tmp_path, monkeypatch):
    """Units of 2: u0a u0b | u1a u1b | u2a u2b | u3a u3b holding x y | x z | y x | x w.

    Run in the order u1, u2, u3, u0 (a lower unit finishing last makes rows of finished units
    duplicates), in index order, and on two workers: every detail names the first copy in
    discovery order, unit 2 keeps nothing (no shard), and the bytes are the same each time.
    """
    import trimesh

    import bptdata.ingest.dedup as I

    src = tmp_path / "in"
    src.mkdir()
    x, y = trimesh.creation.box(extents=[1, 2, 3]), trimesh.creation.icosphere(1)
    z = trimesh.creation.cylinder(radius=1, height=2)
    w = trimesh.creation.torus(1.0, 0.35, 24, 12)
    for unit, (m0, m1) in enumerate([(x, y), (x, z), (y, x), (x, w)]):
        for part, mesh in zip("ab", (m0, m1)):
            mesh.export(src / f"u{unit}{part}.obj")
    pipe = tmp_path / "p.toml"
    pipe.write_text(PIPELINE)
    rewrites, real_job = [], I._rewrite_job

    def rewrite(job, *args):  # in this process; the rewrite itself runs in a sandbox child
        (one,) = job.items  # a RewriteJob
        rewrites.append((job.index, [j for j, _ in one.dup_rows]))
        return real_job(job, *args)

    monkeypatch.setattr(I, "_rewrite_job", rewrite)
    got = {}
    for name, order, workers in [
        ("late", [1, 2, 3, 0], 1),
        ("ordered", [0, 1, 2, 3], 1),
        ("two", [3, 2, 1, 0], 2),
    ]:
        run_in_order(monkeypatch, order)
        rewrites.clear()
        ingest([src], tmp_path / name, pipe, workers=workers)
        assert sorted(rewrites) == [(1, [0]), (2, [0, 1]), (3, [0])], name
        got[name] = dataset_bytes(tmp_path / name)
    assert got["late"] == got["ordered"] == got["two"]
    assert sorted(got["late"]) == [
        "manifest.json",
        "rejects.parquet",
        "shard-00000.parquet",
        "shard-00001.parquet",
        "shard-00003.parquet",
    ]  # unit 2 kept nothing
    rejects = read_rejects(tmp_path / "late").to_pylist()
    assert [(r["source"], r["detail"]) for r in rejects] == [
        ("u1a.obj", "same quantized mesh as u0a.obj (kept)"),
        ("u2a.obj", "same quantized mesh as u0b.obj (kept)"),
        ("u2b.obj", "same quantized mesh as u0a.obj (kept)"),
        ("u3a.obj", "same quantized mesh as u0a.obj (kept)"),
    ]
    kept = [r["source"] for r in iter_records(tmp_path / "late", ["source"])]
    assert kept == ["u0a.obj", "u0b.obj", "u1b.obj", "u3b.obj"]


def test_units_run_in_index_order_and_big_ones_first(tmp_path):
    """One worker: index order. Several: the units over a quarter of a worker's share of the
    bytes first, largest first, then the others in index order (a discovery reject reads
    nothing)."""
    from bptdata.dataset.units import Unit
    from bptdata.ingest.discover import Entry
    from bptdata.ingest.stage import _schedule

    units = []
    for i, kb in enumerate([10, 10, 60, 10, 20, 10, 100, 10]):
        (tmp_path / f"{i}.obj").write_bytes(b"#" * kb * 1024)
        items = [Entry(0, f"{i}.obj")]
        if i == 4:  # a big file that discovery rejected costs nothing
            (tmp_path / "big.obj").write_bytes(b"#" * 200 * 1024)
            items.append(Entry(0, "big.obj", "too_large_file"))
        units.append(Unit(i, items))
    shuffled = units[::-1]
    order = lambda w: [u.index for u in _schedule(shuffled, [str(tmp_path)], w)]  # noqa: E731
    assert order(1) == [0, 1, 2, 3, 4, 5, 6, 7]
    assert order(2) == [6, 2, 0, 1, 3, 4, 5, 7]  # 100 and 60 KB: over 230 KB / 8
    assert order(4) == [6, 2, 4, 0, 1, 3, 5, 7]  # and 20 KB: over 230 KB / 16
