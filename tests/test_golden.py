"""The codec and the preprocessing reproduce the authors' released code on every golden file."""

from __future__ import annotations

import numpy as np
import pytest

from bptdata.codec import decode, encode, face_set, mesh_triangles
from bptdata.io.load import load_mesh
from bptdata.quantize import preprocess

from .conftest import CORPUS, GOLDEN, golden_paths, need_shared

PATHS = golden_paths()


def test_golden_present():
    need_shared()
    assert len(PATHS) == 223


@pytest.mark.parametrize("rel", PATHS or ["<no ../shared>"])
def test_golden_file(rel):
    need_shared()
    g = np.load(GOLDEN / f"{rel}.npz")
    raw = load_mesh(CORPUS / rel)
    q = preprocess(raw.vertices, raw.faces)
    np.testing.assert_array_equal(q.vertices, g["vertices"])
    np.testing.assert_array_equal(q.faces, g["faces"])
    tokens = encode(q.vertices, q.faces)
    np.testing.assert_array_equal(tokens, g["tokens"])
    decoded = decode(g["tokens"])
    assert face_set(decoded) == face_set(mesh_triangles(g["vertices"], g["faces"]))
