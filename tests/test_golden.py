"""The codec and the preprocessing reproduce the authors' released code on every golden file:
the repository's small set (tests/data/golden) always, ../shared's 223 files when present."""

from __future__ import annotations

import numpy as np
import pytest

from bptdata.codec import decode, encode, face_set, mesh_triangles
from bptdata.io.load import load_mesh
from bptdata.quantize import preprocess

from .conftest import CORPUS, GOLDEN, REPO_GOLDEN, golden_paths, need_shared

SHARED_PATHS = golden_paths()
REPO_PATHS = golden_paths(REPO_GOLDEN)


def test_repo_golden_set_present():
    assert len(REPO_PATHS) == 11  # a fresh clone checks these
    for rel in REPO_PATHS:
        assert (REPO_GOLDEN / rel).is_file() and (REPO_GOLDEN / f"{rel}.npz").is_file(), rel


def test_shared_golden_set_present():
    need_shared()
    assert len(SHARED_PATHS) == 223
    assert set(REPO_PATHS) <= set(SHARED_PATHS)  # the same outputs, a subset


def _check(src, npz):
    g = np.load(npz)
    raw = load_mesh(src)
    q = preprocess(raw.vertices, raw.faces)
    np.testing.assert_array_equal(q.vertices, g["vertices"])
    np.testing.assert_array_equal(q.faces, g["faces"])
    tokens = encode(q.vertices, q.faces)
    np.testing.assert_array_equal(tokens, g["tokens"])
    decoded = decode(g["tokens"])
    assert face_set(decoded) == face_set(mesh_triangles(g["vertices"], g["faces"]))


@pytest.mark.parametrize("rel", REPO_PATHS)
def test_repo_golden_file(rel):
    _check(REPO_GOLDEN / rel, REPO_GOLDEN / f"{rel}.npz")


@pytest.mark.parametrize("rel", SHARED_PATHS or ["<no ../shared>"])
def test_golden_file(rel):
    need_shared()
    _check(CORPUS / rel, GOLDEN / f"{rel}.npz")
