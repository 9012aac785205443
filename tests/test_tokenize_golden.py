"""End to end from the files: the golden token streams arrive in the training shards unchanged."""

from __future__ import annotations

import importlib.util

import numpy as np
import pytest

from bptdata.dataset import iter_records, read_rejects
from bptdata.io.load import load_mesh
from bptdata.quantize import preprocess
from bptdata.tokenize import tokenize_dataset

from .conftest import CORPUS, GOLDEN, golden_paths, need_shared
from .mesh_fixtures import write_meshes_dataset


def _assert_golden_tokens(train, prefix: str = ""):
    """Every golden file's row (matched by ``source``) holds exactly the golden tokens."""
    paths = golden_paths()
    assert len(paths) == 223
    rows = {
        r["source"]: r
        for r in iter_records(train, columns=["source", "tokens", "vertices", "faces"])
    }
    assert read_rejects(train).num_rows == 0
    for rel in paths:
        g = np.load(GOLDEN / f"{rel}.npz")
        rec = rows[rel[len(prefix) :]]
        np.testing.assert_array_equal(rec["tokens"], g["tokens"], err_msg=rel)
        np.testing.assert_array_equal(rec["vertices"], g["vertices"], err_msg=rel)
        np.testing.assert_array_equal(rec["faces"], g["faces"], err_msg=rel)


def test_golden_tokens_through_tokenize(tmp_path):
    """Reference preprocessing written as a meshes dataset, then the tokenize stage."""
    need_shared()
    items = []
    for rel in golden_paths():
        raw = load_mesh(CORPUS / rel)
        items.append((rel, preprocess(raw.vertices, raw.faces)))
    meshes = write_meshes_dataset(tmp_path / "meshes", items, shard_rows=64)
    m = tokenize_dataset(meshes, tmp_path / "train", max_len=0, num_points=64, shard_rows=32)
    assert m["counts"] == {"discovered": 223, "kept": 223, "rejected": 0, "reasons": {}}
    _assert_golden_tokens(tmp_path / "train")


@pytest.mark.slow
def test_golden_tokens_from_ingest_to_tokenize(tmp_path):
    """``bptdata ingest`` (reference preset) then ``bptdata tokenize --max-len 0``."""
    need_shared()
    if importlib.util.find_spec("bptdata.ingest.stage") is None:
        pytest.skip(
            "bptdata.ingest.stage (issue 3) is not in this checkout yet: ingest end-to-end skipped"
        )
    from bptdata.ingest.stage import ingest

    ingest([CORPUS / "artist"], tmp_path / "meshes", pipeline="reference", workers=2)
    m = tokenize_dataset(tmp_path / "meshes", tmp_path / "train", max_len=0, num_points=64)
    assert m["counts"]["kept"] == 223
    _assert_golden_tokens(tmp_path / "train", prefix="artist/")
