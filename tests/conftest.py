"""Shared fixtures: where the real-mesh corpus and the golden outputs live."""

from __future__ import annotations

import csv
import os
from pathlib import Path

import pytest

# Ray started by the tests (local instances and `ray start --head`) talks over loopback only
os.environ.setdefault("RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER", "0")

ROOT = Path(__file__).resolve().parent.parent
SHARED = ROOT.parent / "shared"
CORPUS = SHARED / "corpus"
GOLDEN = SHARED / "golden"


def need_shared():
    """Skip the calling test when ../shared (corpus and golden) is not beside the project."""
    if not (CORPUS / "labels.csv").exists() or not (GOLDEN / "index.csv").exists():
        pytest.skip("../shared/corpus and ../shared/golden are absent: corpus tests skipped")


def golden_paths() -> list[str]:
    """Corpus-relative paths of every golden file (empty when ../shared is absent)."""
    index = GOLDEN / "index.csv"
    if not index.exists():
        return []
    with open(index, newline="") as fh:
        return [row["path"] for row in csv.DictReader(fh)]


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
