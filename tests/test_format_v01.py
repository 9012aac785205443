"""Datasets written by bptdata 0.1 (format 1) still read: shards, ``rejects.parquet`` and
``manifest.json`` side by side, with 0.1's key names (ingest: ``bptdata_version``, ``columns``
as names, ``pipeline``; tokenize: ``version``, ``stage``, ``schema`` as ``"name: type"``).

:func:`as_v01` rewrites a finished folder into exactly that layout, so the test needs no
committed data; each reader (bptdata.dataset, stats, tokenize's input, train's row counts)
must give what it gives for the same rows in format 2.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest

from bptdata.dataset import iter_records, load_manifest, read_rejects, verify_dataset
from bptdata.stats import compute_stats
from bptdata.tokenize import tokenize_dataset

from .mesh_fixtures import synthetic_dataset


def as_v01(src: Path, dst: Path) -> Path:
    """A copy of the format-2 dataset ``src`` as bptdata 0.1 wrote it."""
    dst.mkdir(parents=True)
    for shard in sorted((src / "data").glob("*.parquet")):
        shutil.copyfile(shard, dst / shard.name)
    shutil.copyfile(src / "rejects" / "rejects.parquet", dst / "rejects.parquet")
    m = json.loads((src / "manifest.json").read_text())
    for s in m["shards"]:
        s["path"] = s["path"].removeprefix("data/")
    m["rejects"]["path"] = "rejects.parquet"
    del m["format"], m["licences"]
    if m["kind"] == "meshes":
        m["columns"] = [c["name"] for c in m["columns"]]
        m["pipeline"] = "fixture"
        m.pop("stage")
    else:
        m["version"] = m.pop("bptdata_version")
        m["schema"] = [f"{c['name']}: {c['type']}" for c in m.pop("columns")]
    (dst / "manifest.json").write_text(json.dumps(m, indent=2, sort_keys=True))
    return dst


@pytest.fixture(scope="module")
def folders(tmp_path_factory):
    base = tmp_path_factory.mktemp("v01")
    meshes = synthetic_dataset(base / "meshes", 9, shard_rows=4)
    tokenize_dataset(meshes, base / "train", max_len=60, num_points=64, shard_rows=4)
    return {
        "meshes": (meshes, as_v01(meshes, base / "old" / "meshes")),
        "train": (base / "train", as_v01(base / "train", base / "old" / "train")),
    }


@pytest.mark.parametrize("kind", ["meshes", "train"])
def test_a_v01_folder_reads_as_the_same_rows(folders, kind):
    new, old = folders[kind]
    assert not (old / "data").exists() and (old / "shard-00000.parquet").exists()
    verify_dataset(old)
    cols = ["uid", "source", "num_faces"]
    assert list(iter_records(old, cols)) == list(iter_records(new, cols))
    assert read_rejects(old).equals(read_rejects(new))
    m_old, m_new = load_manifest(old), load_manifest(new)
    assert m_old["format"] == 1 and m_new["format"] == 2
    for key in ("kind", "stage", "bptdata_version", "columns", "counts"):
        assert m_old[key] == m_new[key], key


@pytest.mark.parametrize("kind", ["meshes", "train"])
def test_stats_of_a_v01_folder(folders, kind):
    new, old = folders[kind]
    s_old, s_new = compute_stats(old), compute_stats(new)
    assert s_old["kind"] == s_new["kind"] == kind
    assert s_old["counts"] == s_new["counts"]
    assert not s_old.get("warnings")


def test_tokenize_reads_a_v01_meshes_dataset(folders, tmp_path):
    new, old = folders["meshes"]
    tokenize_dataset(old, tmp_path / "t", max_len=60, num_points=64, shard_rows=4)
    want = folders["train"][0]
    for shard in sorted((want / "data").glob("*.parquet")):
        assert (tmp_path / "t" / "data" / shard.name).read_bytes() == shard.read_bytes()
    assert (tmp_path / "t" / "rejects" / "rejects.parquet").read_bytes() == (
        want / "rejects" / "rejects.parquet"
    ).read_bytes()


def test_training_counts_a_v01_dataset(folders):
    pytest.importorskip("torch")
    from bptdata.train.data import count_rows

    new, old = folders["train"]
    assert count_rows(old, 200, 0.2) == count_rows(new, 200, 0.2)


def test_a_shard_is_found_by_its_name_in_either_layout(folders):
    from bptdata.dataset import shard_file

    new, old = folders["meshes"]
    assert shard_file(new, "shard-00000.parquet") == new / "data" / "shard-00000.parquet"
    assert shard_file(old, "shard-00000.parquet") == old / "shard-00000.parquet"
