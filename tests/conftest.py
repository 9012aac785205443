"""Shared fixtures: where the real-mesh corpus and the golden outputs live."""

from __future__ import annotations

import csv
import os
from pathlib import Path

import pytest

# Ray started by the tests (local instances and `ray start --head`) talks over loopback only
os.environ.setdefault("RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER", "0")

ROOT = Path(__file__).resolve().parent.parent
#: the real-mesh corpus, golden outputs and release fixtures beside the project; BPTDATA_SHARED
#: points elsewhere (CI runs the suite a second time with it naming a missing folder, as a
#: fresh clone has none)
SHARED = Path(os.environ.get("BPTDATA_SHARED") or ROOT.parent / "shared")
CORPUS = SHARED / "corpus"
GOLDEN = SHARED / "golden"
#: the small golden set the repository holds (tests/data/golden/README.md): source meshes and
#: the authors' outputs side by side, so token exactness is checked without ../shared
REPO_GOLDEN = ROOT / "tests" / "data" / "golden"


def need_shared():
    """Skip the calling test when ../shared (corpus and golden) is not beside the project."""
    if not (CORPUS / "labels.csv").exists() or not (GOLDEN / "index.csv").exists():
        pytest.skip("../shared/corpus and ../shared/golden are absent: corpus tests skipped")


def golden_paths(golden: Path = GOLDEN) -> list[str]:
    """Corpus-relative paths of every file of a golden set (``GOLDEN``: empty when ../shared is
    absent; ``REPO_GOLDEN``: the repository's own, whose sources sit beside the outputs)."""
    index = golden / "index.csv"
    if not index.exists():
        return []
    with open(index, newline="") as fh:
        return [row["path"] for row in csv.DictReader(fh)]


def golden_sets() -> list[tuple[str, Path, Path]]:
    """(name, corpus root, golden root) of each golden set present: the repository's always,
    ../shared's when it is there."""
    sets = [("repo", REPO_GOLDEN, REPO_GOLDEN)]
    if (GOLDEN / "index.csv").exists() and (CORPUS / "labels.csv").exists():
        sets.append(("shared", CORPUS, GOLDEN))
    return sets


def corpus_labels() -> dict[str, str]:
    """Corpus-relative path -> kind (artist, scan, dense, edge, hostile)."""
    labels = CORPUS / "labels.csv"
    if not labels.exists():
        return {}
    with open(labels, newline="") as fh:
        return {row["path"]: row["kind"] for row in csv.DictReader(fh)}


@pytest.fixture
def shared():
    need_shared()
    return SHARED
