"""A small generated corpus ingested once per session, and a review server over it."""

from __future__ import annotations

import shutil
import threading

import pytest

from bptdata.demo.corpus import generate_corpus
from bptdata.ingest import ingest
from bptdata.review import ReviewServer


@pytest.fixture(scope="session")
def reviewed(tmp_path_factory):
    """(corpus folder, meshes dataset): artist assets kept, scans rejected by the filters."""
    root = tmp_path_factory.mktemp("review")
    corpus = root / "corpus"
    generate_corpus(corpus, seed=3, artist=8, scans=4)
    ingest([corpus], root / "meshes", "default")
    return corpus, root / "meshes"


@pytest.fixture
def dataset(reviewed, tmp_path):
    """A fresh copy of the session's meshes dataset (its decisions file starts empty)."""
    out = tmp_path / "meshes"
    shutil.copytree(reviewed[1], out, ignore=shutil.ignore_patterns("review.jsonl"))
    return out


@pytest.fixture
def server(dataset):
    """A review server on a free port of 127.0.0.1, serving in a thread."""
    s = ReviewServer(dataset, port=0)
    t = threading.Thread(target=s.serve_forever, daemon=True)
    t.start()
    yield s
    s.shutdown()
    s.server_close()
