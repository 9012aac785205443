"""``bptdata ingest`` on the real-mesh corpus: every file accounted for, the right ones kept.

The corpus is ingested once per test session with the default preset (and the artist folder once
with the reference preset); the tests read those datasets back from disk.
"""

from __future__ import annotations

import hashlib
import json
import os
from collections import Counter

import numpy as np
import pyarrow.parquet as pq
import pytest

from bptdata.dataset import iter_records, load_manifest, read_rejects, sha256_file
from bptdata.ingest import ingest
from bptdata.ingest.config import load_pipeline
from bptdata.io.members import member_bytes, split_member
from bptdata.schema import MESH_FIELDS, MESHES_SCHEMA

from ..conftest import CORPUS, GOLDEN, corpus_labels, golden_paths, need_shared
from .test_filters import KNOWN_LOSSES

#: reasons that say nothing specific about the file
GENERIC = {"load_error", "internal_error", "crashed", "timeout", "metrics_error"}


@pytest.fixture(scope="session")
def corpus_run(tmp_path_factory):
    need_shared()
    out = tmp_path_factory.mktemp("ingest") / "meshes"
    manifest = ingest([CORPUS], out, "default", workers=2)
    kept = {r["source"]: r for r in iter_records(out)}
    rejects = {r["source"]: r for r in read_rejects(out).to_pylist()}
    return out, manifest, kept, rejects


@pytest.fixture(scope="session")
def reference_run(tmp_path_factory):
    need_shared()
    out = tmp_path_factory.mktemp("ingest-ref") / "meshes"
    ingest([CORPUS / "artist"], out, "reference", workers=2)
    return out


def _members(path: str, table: dict) -> list[str]:
    """``path`` itself, or the rows of the members of the archive ``path`` (issue 23: an
    archive is a folder, ``rock.obj.bz2/rock.obj``), that ``table`` holds."""
    return [k for k in table if k == path or k.startswith(path + "/")]


def _walk_entries(root) -> int:
    """Files, links and folders named like mesh files under ``root`` (what ingest must see)."""
    n = 0
    for dirpath, dirnames, filenames in os.walk(root):
        n += len(filenames)
        n += sum(1 for d in dirnames if d.lower().endswith(".obj"))
        n += sum(1 for d in dirnames if os.path.islink(os.path.join(dirpath, d)))
    return n


def test_every_file_accounted_for(corpus_run):
    out, manifest, kept, rejects = corpus_run
    c = manifest["counts"]
    assert c["discovered"] == _walk_entries(CORPUS)
    assert c["kept"] + c["rejected"] == c["discovered"]
    assert len(kept) == c["kept"] and len(rejects) == c["rejected"]
    assert set(kept).isdisjoint(rejects)
    for path in corpus_labels():
        assert _members(path, kept) or _members(path, rejects), path
    assert sum(Counter(r["reason"] for r in rejects.values()).values()) == c["rejected"]
    assert dict(Counter(r["reason"] for r in rejects.values())) == c["reasons"]


def test_hostile_rejected_with_specific_reasons(corpus_run):
    _, _, kept, rejects = corpus_run
    hostile = [p for p, k in corpus_labels().items() if k == "hostile"]
    assert len(hostile) == 11
    reasons = {}
    for p in hostile:
        assert p not in kept, p
        assert rejects[p]["reason"] not in GENERIC, (p, rejects[p])
        reasons[p.split("/")[-1]] = rejects[p]["reason"]
    assert reasons["buffer-outside-root.gltf"] == "unsafe_reference"
    assert reasons["mtllib-absolute.obj"] == "unsafe_reference"
    assert reasons["index-out-of-range.obj"] == "index_out_of_range"
    assert reasons["nan-inf-coords.obj"] == "nonfinite_coords"
    assert reasons["truncated.glb"] == "truncated_file"
    assert reasons["zero-bytes.glb"] == "empty_file"
    assert reasons["folder-named.obj"] == "not_a_file"


def test_edge_files_kept_or_specific(corpus_run):
    _, _, kept, rejects = corpus_run
    edge = [p for p, k in corpus_labels().items() if k == "edge"]
    for p in edge:
        for m in _members(p, kept) or _members(p, rejects):
            assert m in kept or rejects[m]["reason"] not in GENERIC, (m, rejects.get(m))


def test_scan_and_dense_rejected_by_filters(corpus_run):
    _, _, kept, rejects = corpus_run
    poor = [p for p, k in corpus_labels().items() if k in ("scan", "dense")]
    assert len(poor) == 16
    assert not set(kept) & set(poor)
    for p in poor:
        assert p not in kept, p
        assert rejects[p]["stage"] == "filter", rejects[p]
        m = json.loads(rejects[p]["metrics"])
        assert m["num_faces"] > 0 and "edge_length_cv" in m  # the metrics travel with it


def test_artist_kept(corpus_run):
    _, _, kept, rejects = corpus_run
    artist = [p for p, k in corpus_labels().items() if k == "artist"]
    copies = ("duplicate", "near_duplicate")  # a copy of a kept mesh is no filter loss
    n_kept = sum(p in kept or rejects[p]["reason"] in copies for p in artist)
    assert n_kept / len(artist) >= 0.97, Counter(
        rejects[p]["reason"] for p in artist if p in rejects
    )
    for p in artist:  # what is not kept is a copy of a kept mesh or a known filter loss
        if p in rejects:
            assert rejects[p]["reason"] in copies or p in KNOWN_LOSSES, rejects[p]


def test_duplicates_name_the_kept_source(corpus_run):
    _, _, kept, rejects = corpus_run
    dups = [r for r in rejects.values() if r["reason"] == "duplicate"]
    assert dups
    for r in dups:
        src = r["detail"].split("same quantized mesh as ")[1].split(" (kept)")[0]
        # a copy of a near-duplicate: "same quantized mesh as a.obj, a near-duplicate of b.obj"
        copy, _, src = src.rpartition(", a near-duplicate of ")
        assert src in kept
        if copy:
            assert rejects[copy]["reason"] == "near_duplicate"
            assert json.loads(r["metrics"])["uid"] == json.loads(rejects[copy]["metrics"])["uid"]
        else:
            assert json.loads(r["metrics"])["uid"] == kept[src]["uid"]
    uids = [r["uid"] for r in kept.values()]
    assert len(uids) == len(set(uids))


def test_manifest_and_shards(corpus_run):
    out, manifest, kept, _ = corpus_run
    on_disk = load_manifest(out)
    assert on_disk["counts"] == manifest["counts"]
    assert on_disk["bptdata_version"]
    assert on_disk["config"] == json.loads(json.dumps(load_pipeline("default").to_dict()))
    assert on_disk["inputs"] == [str(CORPUS.resolve())] or on_disk["inputs"] == [
        os.path.abspath(CORPUS)
    ]
    assert sum(s["rows"] for s in on_disk["shards"]) == len(kept)
    for s in on_disk["shards"]:
        assert sha256_file(out / s["path"]) == s["sha256"]
        assert pq.read_schema(out / s["path"]).names == MESHES_SCHEMA.names
    assert not (out / "_stage").exists()
    assert [f.name for f in MESH_FIELDS] == MESHES_SCHEMA.names[: len(MESH_FIELDS)]


def test_rows_are_valid_quantized_meshes(corpus_run):
    _, _, kept, _ = corpus_run
    for r in kept.values():
        v, f = r["vertices"], r["faces"]
        assert v.dtype == np.int16 and f.dtype == np.int32
        assert v.min() >= 0 and v.max() <= 127
        assert f.min() >= 0 and f.max() < len(v)
        assert r["num_vertices"] == len(v) and r["num_faces"] == len(f)
        assert "/" in r["source"] or "." in r["source"]
        assert "\\" not in r["source"] and not os.path.isabs(r["source"])
        inner = split_member(str(CORPUS / r["source"]))  # a member of an archive
        if inner:
            assert r["file_sha256"] == hashlib.sha256(member_bytes(*inner)).hexdigest()
        else:
            assert r["file_sha256"] == sha256_file(CORPUS / r["source"])


def test_reference_preset_equals_golden(reference_run):
    rows = {r["source"]: r for r in iter_records(reference_run, ["source", "vertices", "faces"])}
    paths = golden_paths()
    assert len(paths) == 223 and len(rows) == sum(k == "artist" for k in corpus_labels().values())
    for rel in paths:
        g = np.load(GOLDEN / f"{rel}.npz")
        r = rows[rel.removeprefix("artist/")]
        np.testing.assert_array_equal(r["vertices"], g["vertices"], err_msg=rel)
        np.testing.assert_array_equal(r["faces"], g["faces"], err_msg=rel)


def test_shards_load_with_common_readers(corpus_run, tmp_path):
    out, manifest, kept, _ = corpus_run
    paths = [str(out / s["path"]) for s in manifest["shards"]]
    n = manifest["counts"]["kept"]
    first = kept[pq.read_table(paths[0], columns=["source"]).column(0)[0].as_py()]

    import duckdb
    import pandas as pd
    import polars as pl

    df = pd.concat([pd.read_parquet(p) for p in paths])
    assert len(df) == n and list(df.columns) == MESHES_SCHEMA.names
    np.testing.assert_array_equal(np.stack(df.iloc[0]["vertices"]), first["vertices"])
    pdf = pl.read_parquet(paths)
    assert pdf.height == n and pdf["faces"][0].to_list() == first["faces"].tolist()
    got = duckdb.sql(f"select count(*), sum(num_faces) from read_parquet({paths!r})").fetchall()[0]
    assert got == (n, sum(r["num_faces"] for r in kept.values()))
    from datasets import load_dataset

    ds = load_dataset("parquet", data_files=paths, split="train", cache_dir=str(tmp_path))
    assert len(ds) == n and ds[0]["vertices"] == first["vertices"].tolist()
