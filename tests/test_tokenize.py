"""The tokenize stage: every row kept or rejected, exact tokens and points, resume, byte identity."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
from click.testing import CliRunner

from bptdata.cli import main
from bptdata.codec import encode
from bptdata.dataset import (
    DatasetError,
    iter_records,
    load_manifest,
    load_record,
    manifest_sha256,
    read_rejects,
    sha256_file,
)
from bptdata.points import sample_surface, uid_seed
from bptdata.quantize import Quantized
from bptdata.schema import TRAIN_FIELDS
from bptdata.tokenize import TRAIN_SCHEMA, TokenizeError, tokenize_dataset

from .mesh_fixtures import synthetic_dataset, synthetic_meshes, write_meshes_dataset

ROOT = Path(__file__).resolve().parent.parent
POINTS = 2048


def _files(d: Path) -> dict[str, bytes]:
    """Every file of a dataset folder except the per-unit markers (they hold timings)."""
    files = (p for p in sorted(d.rglob("*")) if p.is_file() and "_units" not in p.parts)
    return {p.relative_to(d).as_posix(): p.read_bytes() for p in files}


def _bad_items():
    """Rows a meshes dataset should never hold, to check each reject reason."""
    flat = Quantized(  # every face collinear: no area to sample
        np.array([[0, 0, 0], [1, 1, 1], [2, 2, 2]], np.int16), np.array([[0, 1, 2]], np.int32), 0
    )
    out_of_range = Quantized(
        np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0]], np.int16), np.array([[0, 1, 7]], np.int32), 0
    )
    empty = Quantized(np.zeros((0, 3), np.int16), np.zeros((0, 3), np.int32), 3)
    repeated = Quantized(  # a face that repeats a vertex: the codec refuses it
        out_of_range.vertices, np.array([[0, 1, 2], [0, 0, 1]], np.int32), 0
    )
    return [
        ("bad/flat.obj", flat),
        ("bad/index.obj", out_of_range),
        ("bad/empty.obj", empty),
        ("bad/repeated.obj", repeated),
    ]


@pytest.fixture(scope="module")
def meshes(tmp_path_factory):
    items = synthetic_meshes(30)
    items = items[:10] + _bad_items() + items[10:]
    return write_meshes_dataset(tmp_path_factory.mktemp("meshes") / "m", items, shard_rows=7)


@pytest.fixture(scope="module")
def train(meshes, tmp_path_factory):
    out = tmp_path_factory.mktemp("train") / "t"
    manifest = tokenize_dataset(meshes, out, max_len=1500, num_points=POINTS, shard_rows=5)
    return out, manifest


def test_every_row_kept_or_rejected_with_a_reason(meshes, train):
    out, manifest = train
    src = {r["uid"]: r["source"] for r in iter_records(meshes, columns=["uid", "source"])}
    kept = {r["uid"]: r["source"] for r in iter_records(out, columns=["uid", "source"])}
    rej = read_rejects(out).to_pylist()
    rej_uids = {json.loads(r["metrics"])["uid"]: r for r in rej}
    assert len(kept) + len(rej) == len(src) == 34
    assert set(kept) | set(rej_uids) == set(src) and not set(kept) & set(rej_uids)
    reasons = {r["source"]: r["reason"] for r in rej}
    assert reasons["bad/flat.obj"] == "no_surface"
    assert reasons["bad/index.obj"] == "bad_mesh"
    assert reasons["bad/empty.obj"] == "empty_mesh"
    assert reasons["bad/repeated.obj"] == "encode_error"
    assert "repeats a vertex" in next(r["detail"] for r in rej if r["reason"] == "encode_error")
    assert all(r["stage"] == "tokenize" for r in rej)
    too_long = [r for r in rej if r["reason"] == "too_long"]
    assert too_long, "the fixture has meshes over 1500 tokens"
    for r in too_long:
        n = json.loads(r["metrics"])["num_tokens"]
        assert n > 1500 and f"{n} tokens > max_len 1500" in r["detail"]
        assert r["source"] in r["detail"]
    c = manifest["counts"]
    assert (c["discovered"], c["kept"], c["rejected"]) == (34, len(kept), len(rej))
    assert sum(c["reasons"].values()) == len(rej)


def test_rows_hold_exact_tokens_mesh_and_seeded_points(meshes, train):
    out, _ = train
    src = {r["uid"]: r for r in iter_records(meshes)}
    n = 0
    for rec in iter_records(out):
        m = src[rec["uid"]]
        assert rec["source"] == m["source"]
        np.testing.assert_array_equal(rec["vertices"], m["vertices"])
        np.testing.assert_array_equal(rec["faces"], m["faces"])
        np.testing.assert_array_equal(rec["tokens"], encode(m["vertices"], m["faces"]))
        assert rec["num_tokens"] == len(rec["tokens"]) <= 1500
        assert (rec["num_faces"], rec["num_vertices"]) == (len(m["faces"]), len(m["vertices"]))
        assert rec["ratio"] == pytest.approx(rec["num_tokens"] / (9 * rec["num_faces"]), 1e-6)
        p, nrm, _ = sample_surface(m["vertices"], m["faces"], POINTS, uid_seed(rec["uid"]))
        np.testing.assert_array_equal(rec["points"], p.astype(np.float16).astype(np.float32))
        np.testing.assert_array_equal(rec["normals"], nrm.astype(np.float16).astype(np.float32))
        n += 1
    assert n > 20


def test_shards_schema_row_groups_and_manifest(meshes, train):
    out, manifest = train
    assert manifest == {k: v for k, v in load_manifest(out).items()} | {
        "timings": manifest["timings"]
    }
    assert manifest["inputs"]["meshes_manifest_sha256"] == manifest_sha256(meshes)
    assert manifest["inputs"]["rows"] == 34
    assert manifest["config"] == {
        "max_len": 1500,
        "num_points": POINTS,
        "shard_rows": 5,
        "row_group_rows": 8,
        "seed": 0,
        "bits": 7,
    }
    assert len(manifest["shards"]) == 7  # ceil(34 / 5) units, each kept something
    for s in manifest["shards"]:
        pf = pq.ParquetFile(out / s["path"])
        assert pf.schema_arrow.names == [f.name for f in TRAIN_FIELDS]
        assert pf.schema_arrow.field("points").type == TRAIN_SCHEMA.field("points").type
        assert s["rows"] == pf.metadata.num_rows <= 5
        assert all(
            pf.metadata.row_group(g).num_rows <= 8 for g in range(pf.metadata.num_row_groups)
        )


def test_load_record_random_access(train):
    out, _ = train
    recs = list(iter_records(out))
    for want in (recs[0], recs[len(recs) // 2], recs[-1]):
        got = load_record(out, want["uid"])
        assert got.keys() == want.keys()
        for k in want:
            np.testing.assert_array_equal(got[k], want[k])
    assert load_record(out, recs[3]["uid"], columns=["uid", "num_tokens"]) == {
        "uid": recs[3]["uid"],
        "num_tokens": recs[3]["num_tokens"],
    }
    with pytest.raises(KeyError, match="no row with uid"):
        load_record(out, "nope")


def test_max_len_zero_keeps_every_length(meshes, tmp_path):
    m = tokenize_dataset(meshes, tmp_path / "t", max_len=0, num_points=16, shard_rows=64)
    assert "too_long" not in m["counts"]["reasons"]
    assert m["counts"]["kept"] == 30  # all but the four bad rows
    assert max(r["num_tokens"] for r in iter_records(tmp_path / "t", ["num_tokens"])) > 1500


def test_meshes_dataset_without_a_root_column(tmp_path):
    """A meshes dataset written before ``root`` existed tokenizes, its rows from input 0."""
    import pyarrow.parquet as pq

    ds = synthetic_dataset(tmp_path / "m", 6, shard_rows=4)
    for shard in sorted(ds.glob("data/shard-*.parquet")):
        pq.write_table(pq.read_table(shard).drop_columns(["root"]), shard)
    manifest = json.loads((ds / "manifest.json").read_text())
    for s in manifest["shards"]:  # as that older dataset recorded its own shards
        s["sha256"] = sha256_file(ds / s["path"])
    (ds / "manifest.json").write_text(json.dumps(manifest))
    m = tokenize_dataset(ds, tmp_path / "t", max_len=0, num_points=16)
    assert m["counts"]["kept"] == 6
    assert [r["root"] for r in iter_records(tmp_path / "t", ["root"])] == [0] * 6


def test_quality_carried_into_the_shards(tmp_path):
    """Each row's quality comes from its meshes row; NaN where the meshes dataset has none."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    ds = synthetic_dataset(tmp_path / "m", 6, shard_rows=6)
    shard = next(ds.glob("data/shard-*.parquet"))
    table = pq.read_table(shard)
    quality = pa.array([0.1 * k for k in range(6)], pa.float32())
    pq.write_table(table.append_column(pa.field("quality", pa.float32()), quality), shard)
    manifest = json.loads((ds / "manifest.json").read_text())  # as an ingest with it would say
    for s in manifest["shards"]:
        if s["path"] == shard.relative_to(ds).as_posix():
            s["sha256"] = sha256_file(shard)
    (ds / "manifest.json").write_text(json.dumps(manifest))
    tokenize_dataset(ds, tmp_path / "t", max_len=0, num_points=16)
    got = {r["source"]: r["quality"] for r in iter_records(tmp_path / "t", ["source", "quality"])}
    want = dict(zip(table.column("source").to_pylist(), quality.to_pylist()))
    assert got == pytest.approx(want)
    tokenize_dataset(
        synthetic_dataset(tmp_path / "m2", 3), tmp_path / "t2", max_len=0, num_points=16
    )
    assert all(np.isnan(r["quality"]) for r in iter_records(tmp_path / "t2", ["quality"]))


def test_one_and_two_workers_give_identical_bytes(meshes, train, tmp_path):
    out, _ = train
    tokenize_dataset(
        meshes, tmp_path / "w2", max_len=1500, num_points=POINTS, shard_rows=5, workers=2
    )
    assert _files(tmp_path / "w2") == _files(out)


def test_resume_after_lost_units_gives_identical_bytes(meshes, train, tmp_path):
    out, _ = train
    d = tmp_path / "t"
    tokenize_dataset(meshes, d, max_len=1500, num_points=POINTS, shard_rows=5)
    # a run killed mid-way: two units never finished, one left a half-written temporary shard
    for i in (2, 5):
        (d / "_units" / f"{i:05d}.json").unlink()
        (d / "data" / f"shard-{i:05d}.parquet").unlink()
    (d / "manifest.json").unlink()
    (d / "data" / "shard-00002.parquet.tmp").write_bytes(b"PAR1 half a shard")
    tokenize_dataset(meshes, d, max_len=1500, num_points=POINTS, shard_rows=5)
    assert _files(d) == _files(out)


def test_rerun_with_another_config_is_refused(meshes, train):
    out, _ = train
    with pytest.raises(DatasetError, match="another configuration"):
        tokenize_dataset(meshes, out, max_len=9600, num_points=POINTS, shard_rows=5)


def test_bad_arguments(meshes, tmp_path):
    with pytest.raises(TokenizeError, match="max_len"):
        tokenize_dataset(meshes, tmp_path / "t", max_len=-1)
    with pytest.raises(TokenizeError, match="num_points"):
        tokenize_dataset(meshes, tmp_path / "t", num_points=0)
    with pytest.raises(DatasetError, match="no manifest.json"):
        tokenize_dataset(tmp_path, tmp_path / "t")


def test_cli_tokenize(meshes, tmp_path):
    r = CliRunner().invoke(
        main,
        [
            "tokenize",
            str(meshes),
            "--out",
            str(tmp_path / "t"),
            "--max-len",
            "1500",
            "--points",
            "64",
            "--shard-rows",
            "8",
        ],
    )
    assert r.exit_code == 0, r.output
    m = load_manifest(tmp_path / "t")
    assert f"-> {m['counts']['kept']} kept, {m['counts']['rejected']} rejected" in r.output
    assert f"rejected too_long: {m['counts']['reasons']['too_long']}" in r.output
    assert "rejected no_surface: 1" in r.output
    r = CliRunner().invoke(main, ["tokenize", str(tmp_path), "--out", str(tmp_path / "x")])
    assert r.exit_code == 1 and "no manifest.json" in r.output


def test_full_50k_points(tmp_path):
    meshes = synthetic_dataset(tmp_path / "m", 6, shard_rows=4)
    m = tokenize_dataset(meshes, tmp_path / "t", shard_rows=4)  # defaults: 9600, 50000 points
    assert m["config"]["num_points"] == 50_000 and m["config"]["max_len"] == 9600
    assert m["counts"]["kept"] == 6
    for rec in iter_records(tmp_path / "t", columns=["points", "normals"]):
        assert rec["points"].shape == rec["normals"].shape == (50_000, 3)
        assert np.abs(rec["points"]).max() <= 1.0
        np.testing.assert_allclose(np.linalg.norm(rec["normals"], axis=1), 1.0, atol=2e-3)


_KILL_ARGS = ["--max-len", "0", "--points", "4096", "--shard-rows", "2", "--workers", "2"]


def _cli(meshes, out):
    return [sys.executable, "-m", "bptdata.cli", "tokenize", str(meshes), "--out", str(out)]


@pytest.mark.slow
def test_sigkill_midway_and_rerun_gives_identical_bytes(tmp_path):
    meshes = synthetic_dataset(tmp_path / "m", 60, shard_rows=16)
    ref = tmp_path / "ref"
    subprocess.run(_cli(meshes, ref) + _KILL_ARGS, check=True, capture_output=True, cwd=ROOT)
    out = tmp_path / "killed"
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    proc = subprocess.Popen(
        _cli(meshes, out) + _KILL_ARGS,
        cwd=ROOT,
        env=env,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        start_new_session=True,  # its own process group: the kill reaches the pool workers too
    )
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline and len(list((out / "_units").glob("0*.json"))) < 3:
        time.sleep(0.005)
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    done = len(list((out / "_units").glob("0*.json")))
    assert 3 <= done < 30, f"kill landed at {done} of 30 units: not midway"
    assert not (out / "manifest.json").exists()
    subprocess.run(_cli(meshes, out) + _KILL_ARGS, check=True, capture_output=True, cwd=ROOT)
    assert _files(out) == _files(ref)


def test_damaged_input_shard_names_the_file(tmp_path):
    meshes = synthetic_dataset(tmp_path / "m", 4, shard_rows=4)
    shard = meshes / "data" / "shard-00000.parquet"
    shard.write_bytes(shard.read_bytes()[:200])  # truncated after the manifest was written
    with pytest.raises(
        DatasetError, match=r"shard-00000.parquet: damaged .* re-run the bptdata ingest"
    ):
        tokenize_dataset(meshes, tmp_path / "t", num_points=16)
    assert not (tmp_path / "t").exists()  # checked before anything is written
