"""End to end from the files: the golden token streams arrive in the training shards unchanged
(the repository's golden set always, ../shared's when present)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from bptdata.dataset import iter_records, read_rejects
from bptdata.ingest import ingest
from bptdata.io.load import load_mesh
from bptdata.quantize import preprocess
from bptdata.tokenize import tokenize_dataset

from .conftest import CORPUS, GOLDEN, REPO_GOLDEN, corpus_labels, golden_paths, need_shared
from .mesh_fixtures import write_meshes_dataset


def _assert_golden_tokens(train, golden: Path, prefix: str = ""):
    """Every golden file's row (matched by ``source``) holds exactly the golden tokens."""
    paths = golden_paths(golden)
    assert paths
    rows = {
        r["source"]: r
        for r in iter_records(train, columns=["source", "tokens", "vertices", "faces"])
    }
    assert read_rejects(train).num_rows == 0
    for rel in paths:
        g = np.load(golden / f"{rel}.npz")
        rec = rows[rel[len(prefix) :]]
        np.testing.assert_array_equal(rec["tokens"], g["tokens"], err_msg=rel)
        np.testing.assert_array_equal(rec["vertices"], g["vertices"], err_msg=rel)
        np.testing.assert_array_equal(rec["faces"], g["faces"], err_msg=rel)


def _through_tokenize(tmp_path, corpus: Path, golden: Path):
    """Reference preprocessing written as a meshes dataset, then the tokenize stage."""
    items = []
    for rel in golden_paths(golden):
        raw = load_mesh(corpus / rel)
        items.append((rel, preprocess(raw.vertices, raw.faces)))
    meshes = write_meshes_dataset(tmp_path / "meshes", items, shard_rows=64)
    m = tokenize_dataset(meshes, tmp_path / "train", max_len=0, num_points=64, shard_rows=32)
    n = len(items)
    assert m["counts"] == {"discovered": n, "kept": n, "rejected": 0, "reasons": {}}
    _assert_golden_tokens(tmp_path / "train", golden)


def test_repo_golden_tokens_through_tokenize(tmp_path):
    _through_tokenize(tmp_path, REPO_GOLDEN, REPO_GOLDEN)


def test_golden_tokens_through_tokenize(tmp_path):
    need_shared()
    _through_tokenize(tmp_path, CORPUS, GOLDEN)


def test_repo_golden_from_ingest_to_tokenize(tmp_path):
    """``bptdata ingest`` (reference preset) then ``bptdata tokenize --max-len 0``."""
    ingest([REPO_GOLDEN / "artist"], tmp_path / "meshes", pipeline="reference", workers=2)
    m = tokenize_dataset(tmp_path / "meshes", tmp_path / "train", max_len=0, num_points=64)
    assert m["counts"]["kept"] == len(golden_paths(REPO_GOLDEN))
    _assert_golden_tokens(tmp_path / "train", REPO_GOLDEN, prefix="artist/")


@pytest.mark.slow
def test_golden_tokens_from_ingest_to_tokenize(tmp_path):
    """The whole artist corpus (golden files and the rest) through ingest and tokenize."""
    need_shared()
    ingest([CORPUS / "artist"], tmp_path / "meshes", pipeline="reference", workers=2)
    m = tokenize_dataset(tmp_path / "meshes", tmp_path / "train", max_len=0, num_points=64)
    artist = [p for p, k in corpus_labels().items() if k == "artist"]
    assert m["counts"]["kept"] == len(artist)  # the reference preset keeps every artist file
    _assert_golden_tokens(tmp_path / "train", GOLDEN, prefix="artist/")
