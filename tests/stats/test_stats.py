"""``bptdata stats``: counts, distributions and ratios read back from real dataset folders."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pyarrow as pa
import pytest
from click.testing import CliRunner

from bptdata.cli import main
from bptdata.codec import encode
from bptdata.dataset.folder import finalize
from bptdata.dataset.units import UnitResult, write_unit
from bptdata.record import Reject
from bptdata.schema import (
    MESH_FIELDS,
    TRAIN_FIELDS,
    TRIPLE_F16,
    TRIPLE_I16,
    TRIPLE_I32,
    triples_column,
)
from bptdata.stats import compute_stats, render_terminal
from bptdata.stats.report import write_report
from bptdata.tokenizers import amt, block_only

from ..conftest import GOLDEN, golden_paths, need_shared


def grid_mesh(nx: int, ny: int, scale: int = 3, z: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """A quantized (nx x ny)-quad grid in the plane z, split into 2 nx ny triangles."""
    xs, ys = np.meshgrid(np.arange(nx + 1), np.arange(ny + 1), indexing="ij")
    v = np.stack([xs.ravel() * scale, ys.ravel() * scale, np.full(xs.size, z)], 1)
    idx = np.arange(v.shape[0]).reshape(nx + 1, ny + 1)
    a, b = idx[:-1, :-1].ravel(), idx[1:, :-1].ravel()
    c, d = idx[1:, 1:].ravel(), idx[:-1, 1:].ravel()
    f = np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)])
    return v.astype(np.int16), f.astype(np.int32)


def mesh_table(
    meshes: list[tuple[str, np.ndarray, np.ndarray]], kind: str, tokens=None
) -> pa.Table:
    """Rows of a meshes or training dataset (MESH_FIELDS / TRAIN_FIELDS) for (source, V, F)."""
    n = len(meshes)
    verts = [m[1] for m in meshes]
    faces = [m[2] for m in meshes]
    cols = {
        "uid": pa.array([f"uid-{i:06d}-{m[0]}" for i, m in enumerate(meshes)]),
        "source": pa.array([m[0] for m in meshes]),
        "root": pa.array([0] * n, pa.int32()),
    }
    if kind == "meshes":
        cols["vertices"] = triples_column(verts, TRIPLE_I16)
        cols["faces"] = triples_column(faces, TRIPLE_I32)
        cols["num_vertices"] = pa.array([len(v) for v in verts], pa.int32())
        cols["num_faces"] = pa.array([len(f) for f in faces], pa.int32())
        return pa.table(cols, schema=pa.schema(MESH_FIELDS))
    toks = tokens if tokens is not None else [encode(v, f) for v, f in zip(verts, faces)]
    pts = [np.zeros((4, 3), np.float16)] * n
    cols["tokens"] = pa.array([t.astype(np.int16) for t in toks], pa.list_(pa.int16()))
    cols["num_tokens"] = pa.array([len(t) for t in toks], pa.int32())
    cols["num_faces"] = pa.array([len(f) for f in faces], pa.int32())
    cols["num_vertices"] = pa.array([len(v) for v in verts], pa.int32())
    cols["ratio"] = pa.array([len(t) / (9 * len(f)) for t, f in zip(toks, faces)], pa.float32())
    cols["quality"] = pa.array([np.nan] * n, pa.float32())
    cols["vertices"] = triples_column(verts, TRIPLE_I16)
    cols["faces"] = triples_column(faces, TRIPLE_I32)
    cols["points"] = triples_column(pts, TRIPLE_F16)
    cols["normals"] = triples_column(pts, TRIPLE_F16)
    return pa.table(cols, schema=pa.schema(TRAIN_FIELDS))


def write_dataset(
    out: Path,
    meshes: list[tuple[str, np.ndarray, np.ndarray]],
    kind: str = "meshes",
    rejects: list[dict] | None = None,
    inputs=None,
    unit_rows: int = 1000,
    tokens=None,
) -> Path:
    """A finished dataset folder written through :mod:`bptdata.dataset` (units, finalize)."""
    rejects = list(rejects or [])
    chunks = [meshes[i : i + unit_rows] for i in range(0, len(meshes), unit_rows)] or [[]]
    for u, chunk in enumerate(chunks):
        tok = None if tokens is None else tokens[u * unit_rows : u * unit_rows + len(chunk)]
        table = mesh_table(chunk, kind, tok) if chunk else None
        rej = [Reject(**r) for r in rejects] if u == 0 else []
        write_unit(out, u, UnitResult(table, rej, discovered=len(chunk) + len(rej)))
    manifest = {"kind": kind, "stage": "test"}
    if inputs is not None:
        manifest["inputs"] = inputs
    finalize(out, manifest, len(chunks))
    return out


# ---------------------------------------------------------------------------- small datasets


def test_counts_and_distributions(tmp_path):
    meshes = [(f"g{i}.obj", *grid_mesh(2 + i, 3)) for i in range(5)]
    rejects = [
        {"source": "a.obj", "stage": "filter", "reason": "too_few_faces", "detail": "2 faces"},
        {"source": "b.obj", "stage": "load", "reason": "load_error", "detail": "bad header"},
        {"source": "c.obj", "stage": "filter", "reason": "too_few_faces", "detail": "1 face"},
    ]
    d = write_dataset(tmp_path / "ds", meshes, "meshes", rejects)
    s = compute_stats(d)
    assert s["kind"] == "meshes"
    c = s["counts"]
    assert (c["discovered"], c["kept"], c["rejected"], c["rows_read"]) == (8, 5, 3, 5)
    assert c["reasons"] == {"load_error": 1, "too_few_faces": 2}
    assert c["by_stage"] == {"filter": {"too_few_faces": 2}, "load": {"load_error": 1}}
    faces = [len(m[2]) for m in meshes]
    toks = [len(encode(m[1], m[2])) for m in meshes]
    assert s["totals"] == {
        "faces": sum(faces),
        "vertices": sum(len(m[1]) for m in meshes),
        "tokens": sum(toks),
    }
    assert s["ratio"]["total"] == sum(toks) / (9 * sum(faces))
    df = s["distributions"]["faces"]
    assert (df["min"], df["max"], df["count"]) == (min(faces), max(faces), 5)
    assert df["quantiles"]["p50"] == float(np.median(faces))
    assert sum(df["hist"]["counts"]) == 5
    assert [r["meshes"] for r in s["token_limits"]] == [5, 5, 5, 5]
    # rejects sampled per reason, with their details
    got = {r["source"] for r in s["samples"]["rejected"]["too_few_faces"]}
    assert got == {"a.obj", "c.obj"}
    assert len(s["samples"]["kept"]) == 5
    assert s["warnings"] == []
    # tokenizer table: BPT total equals the dataset's, vanilla is 1
    rows = {r["name"]: r for r in s["tokenizers"]["rows"]}
    assert rows["bpt"]["tokens"] == sum(toks)
    assert rows["vanilla"]["ratio"] == 1.0
    expect_block = sum(block_only(m[1], m[2]).num_tokens for m in meshes)
    assert rows["block"]["tokens"] == expect_block
    assert rows["amt"]["tokens"] == sum(amt(m[1], m[2]).num_tokens for m in meshes)
    assert len(s["avd"]["pairs"]["bpt"]) == 64
    json.dumps(s)  # JSON-serializable
    text = render_terminal(s)
    for word in ("too_few_faces", "compression ratio", "AMT", "AVD@t", "<= 9600"):
        assert word in text


def test_quality_distribution_and_lowest_kept(tmp_path):
    meshes = [(f"g{i}.obj", *grid_mesh(2 + i, 3)) for i in range(6)]
    table = mesh_table(meshes, "meshes")
    quality = [0.9, 0.55, 0.7, 0.51, 0.99, 0.6]
    table = table.append_column(pa.field("quality", pa.float32()), pa.array(quality, pa.float32()))
    out = tmp_path / "ds"
    write_unit(out, 0, UnitResult(table, [], discovered=len(meshes)))
    finalize(out, {"kind": "meshes", "config": {"filters": {"min_quality": 0.5}}}, 1)
    s = compute_stats(out, compare=False, samples=3)
    q = s["quality"]
    assert q["threshold"] == 0.5 and q["distribution"]["count"] == 6
    assert q["distribution"]["min"] == pytest.approx(0.51)
    assert [r["source"] for r in q["lowest_kept"]] == ["g3.obj", "g1.obj", "g5.obj"]
    assert "quality" in render_terminal(s)
    html = write_report(s, tmp_path / "rep").read_text()
    assert "closest to the quality threshold" in html and "quality 0.510" in html


def test_token_limit_shares(tmp_path):
    # a 40 x 40 grid has 3200 faces and about 7000 BPT tokens
    small = ("s.obj", *grid_mesh(2, 2))
    big = ("b.obj", *grid_mesh(40, 40, scale=2))
    nt_big = len(encode(big[1], big[2]))
    assert 4096 < nt_big <= 9600, nt_big
    d = write_dataset(tmp_path / "ds", [small, big, small], "train")
    s = compute_stats(d, compare=False)
    assert s["kind"] == "train"
    shares = {r["label"]: (r["meshes"], r["share"]) for r in s["token_limits"]}
    assert shares["4k"] == (2, 2 / 3)
    assert shares["9600"] == (3, 1.0)
    assert s["tokenizers"]["rows"] == [] and s["avd"]["pairs"] == {}


def test_train_tokens_that_do_not_match_are_reported(tmp_path):
    v, f = grid_mesh(3, 3)
    wrong = encode(*grid_mesh(3, 3, scale=5))
    d = write_dataset(
        tmp_path / "ds", [("a.obj", v, f), ("b.obj", v, f)], "train", tokens=[encode(v, f), wrong]
    )
    s = compute_stats(d)
    assert s["tokenizers"]["meshes"] == 1 and s["tokenizers"]["errors"] == 1
    assert any("not compared" in w for w in s["warnings"])


def test_reservoir_bounds_and_limit(tmp_path):
    meshes = [(f"g{i}.obj", *grid_mesh(1 + i % 7, 2)) for i in range(300)]
    d = write_dataset(tmp_path / "ds", meshes, "meshes", unit_rows=64)
    s = compute_stats(d, compare=False, reservoir=50, samples=7)
    assert len(s["scatter"]["faces"]) == 50
    assert len(s["samples"]["kept"]) == 7
    assert not s["distributions"]["faces"]["quantiles_exact"]
    assert s["distributions"]["faces"]["count"] == 300  # exact counters see every row
    again = compute_stats(d, compare=False, reservoir=50, samples=7)
    assert again["samples"] == s["samples"]  # seeded
    part = compute_stats(d, compare=False, limit=10)
    assert part["counts"]["rows_read"] == 10


@pytest.mark.slow
def test_workers_give_the_same_result(tmp_path):
    meshes = [(f"g{i}.obj", *grid_mesh(1 + i % 5, 1 + i % 3, scale=1 + i % 3)) for i in range(120)]
    rejects = [
        {"source": f"r{i}.obj", "stage": "filter", "reason": f"reason_{i % 3}", "detail": ""}
        for i in range(20)
    ]
    d = write_dataset(tmp_path / "ds", meshes, "meshes", rejects, unit_rows=30)
    one = compute_stats(d, reservoir=100, samples=5, workers=1)
    two = compute_stats(d, reservoir=100, samples=5, workers=2)
    assert json.dumps(one) == json.dumps(two)
    assert len(one["scatter"]["faces"]) == 100 and one["counts"]["rows_read"] == 120
    assert compute_stats(d, compare=False, limit=45, workers=2)["counts"]["rows_read"] == 45


def test_not_a_dataset(tmp_path):
    from bptdata.dataset import DatasetError

    with pytest.raises(DatasetError, match="manifest.json"):
        compute_stats(tmp_path)
    r = CliRunner().invoke(main, ["stats", str(tmp_path)])
    assert r.exit_code != 0 and "manifest.json" in r.output


def test_cli_json_and_text(tmp_path):
    d = write_dataset(tmp_path / "ds", [("a.obj", *grid_mesh(3, 2))], "meshes")
    r = CliRunner().invoke(main, ["stats", str(d), "--json"])
    assert r.exit_code == 0, r.output
    s = json.loads(r.output)
    assert s["counts"]["kept"] == 1 and s["tokenizers"]["rows"][0]["name"] == "vanilla"
    r = CliRunner().invoke(main, ["stats", str(d)])
    assert r.exit_code == 0 and "compression ratio" in r.output


# ---------------------------------------------------------------------------- artist corpus


def _golden_meshes():
    out = []
    for rel in golden_paths():
        g = np.load(GOLDEN / f"{rel}.npz")
        out.append((rel, g["vertices"], g["faces"], g["tokens"]))
    return out


@pytest.mark.slow
def test_artist_corpus_ratio_equals_golden(tmp_path):
    need_shared()
    gm = _golden_meshes()
    expect = sum(len(t) for *_, t in gm) / (9 * sum(len(f) for _, _, f, _ in gm))
    meshes = [(rel, v, f) for rel, v, f, _ in gm]
    # a meshes dataset: stats encodes every mesh itself
    d = write_dataset(tmp_path / "meshes", meshes, "meshes", unit_rows=100)
    s = compute_stats(d)
    assert s["ratio"]["total"] == expect
    rows = {r["name"]: r for r in s["tokenizers"]["rows"]}
    assert rows["bpt"]["ratio"] == expect
    assert rows["vanilla"]["ratio"] == 1.0
    # ordering the paper's Table 1 shows: BPT < block-only < AMT < vanilla
    assert rows["bpt"]["ratio"] < rows["block"]["ratio"] < rows["amt"]["ratio"] < 1.0
    # a training dataset holding the golden tokens gives the same ratio from its stored tokens
    t = write_dataset(tmp_path / "train", meshes, "train", unit_rows=100, tokens=[g[3] for g in gm])
    st = compute_stats(t, compare=False)
    assert st["ratio"]["total"] == expect
    assert st["totals"] == s["totals"]


# ---------------------------------------------------------------------------- memory bound

_MEASURE = textwrap.dedent(
    """
    import resource, sys, json
    from bptdata.stats import compute_stats
    s = compute_stats(sys.argv[1], reservoir=1000)
    print(json.dumps({"rows": s["counts"]["rows_read"],
                      "rss_kb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss}))
    """
)


def _peak(path: Path) -> dict:
    env = dict(os.environ, PYTHONPATH=str(Path(__file__).resolve().parents[2]))
    out = subprocess.run(
        [sys.executable, "-c", _MEASURE, str(path)], capture_output=True, text=True, env=env
    )
    assert out.returncode == 0, out.stderr
    return json.loads(out.stdout)


def _tiny_meshes(n: int):
    rng = np.random.default_rng(0)
    out = []
    for i in range(n):
        v, f = grid_mesh(1 + i % 3, 1 + (i // 3) % 2, scale=1 + i % 5)
        v = v + rng.integers(0, 100, size=3).astype(np.int16)
        out.append((f"gen/{i:05d}.obj", v, f))
    return out


@pytest.mark.slow
def test_memory_bounded_10k_rows(tmp_path):
    meshes = _tiny_meshes(10_000)
    small = write_dataset(tmp_path / "small", meshes[:1000], "meshes", unit_rows=500)
    big = write_dataset(tmp_path / "big", meshes, "meshes", unit_rows=500)
    a, b = _peak(small), _peak(big)
    assert (a["rows"], b["rows"]) == (1000, 10_000)
    print(f"peak RSS: 1k rows {a['rss_kb'] / 1024:.1f} MiB, 10k rows {b['rss_kb'] / 1024:.1f} MiB")
    # ten times the rows may not cost more than a fixed few MiB of memory
    assert b["rss_kb"] - a["rss_kb"] < 16 * 1024
