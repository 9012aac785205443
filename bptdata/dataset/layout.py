"""Where the files of a dataset folder are, and its manifest as every reader sees it.

A dataset folder (format 2, bptdata 0.2 on)::

    README.md                 dataset card with the Hugging Face hub's metadata block
    manifest.json             what the dataset is and how it was made, shards with sha256
    data/shard-00000.parquet  kept rows, one shard per unit that kept any: nothing else here,
                              so any Parquet reader reads the rows by this folder's path
    rejects/rejects.parquet   every rejected input with stage, reason, detail, metrics
    _units/                   per-unit done markers and the run's fingerprint (a resume's)

A README.md beside the shards breaks pyarrow's, pandas' and polars' folder readers (they read
every file not named ``_*`` or ``.*`` as Parquet) and the hub wants the card at the top: so the
shards have a folder of their own. bptdata 0.1 (format 1) wrote shards, ``rejects.parquet`` and
``manifest.json`` side by side with other key names; :func:`load_manifest` reads both.
"""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path

import pyarrow.parquet as pq

from ..errors import DatasetError

#: the layout this bptdata writes (1: bptdata 0.1, shards beside the manifest)
FORMAT = 2
MANIFEST = "manifest.json"
CARD = "README.md"
DATA_DIR = "data"
REJECTS_DIR = "rejects"
REJECTS = f"{REJECTS_DIR}/rejects.parquet"
UNITS_DIR = "_units"
#: the rejects table of a format-1 folder
REJECTS_V1 = "rejects.parquet"
#: rows per Parquet row group: small enough for random access to one mesh
ROW_GROUP_ROWS = 64

#: what re-makes a damaged dataset of each kind: its stage, re-run with the same arguments
REMAKE = {
    "meshes": "re-run the bptdata ingest command that made it (it redoes the damaged unit)",
    "train": "re-run the bptdata tokenize command that made it (it redoes the damaged unit)",
}
_STAGE_OF_KIND = {"meshes": "ingest", "train": "tokenize"}


def shard_name(index: int) -> str:
    """A unit's shard, relative to the dataset folder."""
    return f"{DATA_DIR}/shard-{index:05d}.parquet"


def remake_hint(manifest: dict | None) -> str:
    """What to do about a damaged dataset folder: re-run the stage that made it."""
    kind = (manifest or {}).get("kind")
    return REMAKE.get(kind, "re-run the bptdata command that made it")


def sha256_file(path: str | os.PathLike, chunk: int = 1 << 20) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        while block := fh.read(chunk):
            h.update(block)
    return h.hexdigest()


def upgrade_manifest(m: dict) -> dict:
    """A format-1 manifest (bptdata 0.1) with the keys of format 2; format 2 as it is.

    0.1's ingest wrote ``bptdata_version`` and ``columns`` (names), its tokenize ``version``,
    ``stage`` and ``schema`` (``"name: type"``); format 2 has ``bptdata_version``, ``stage`` and
    ``columns`` as ``[{"name", "type"}]`` in both. Shard and rejects paths stay as written: they
    are relative to the folder either way.
    """
    if m.get("format", 1) >= 2:
        return m
    m = dict(m)
    m["format"] = 1
    if "bptdata_version" not in m and "version" in m:
        m["bptdata_version"] = m.pop("version")
    m.setdefault("stage", _STAGE_OF_KIND.get(m.get("kind"), ""))
    if "schema" in m:  # tokenize's "name: type" strings
        m["columns"] = [dict(zip(("name", "type"), s.split(": ", 1))) for s in m.pop("schema")]
    elif isinstance(m.get("columns"), list):
        m["columns"] = [c if isinstance(c, dict) else {"name": c} for c in m["columns"]]
    return m


def load_manifest(path: str | os.PathLike) -> dict:
    """The manifest of a finished dataset folder (either format), with format 2's keys.

    Raises
    ------
    DatasetError
        When there is none, or it is not a JSON object with a list of shards (truncated).
    """
    p = Path(path) / MANIFEST
    if not p.exists():
        raise DatasetError(f"{path}: no {MANIFEST}; is it a bptdata dataset (finished run)?")
    try:
        m = json.loads(p.read_text())
        if not isinstance(m, dict) or not isinstance(m.get("shards"), list):
            raise ValueError("not a dataset manifest (no list of shards)")
    except (UnicodeDecodeError, ValueError) as exc:  # JSONDecodeError too
        raise DatasetError(
            f"{p}: damaged ({exc}); re-run the command that made {path} to rewrite it"
        ) from None
    m = upgrade_manifest(m)
    if m["shards"] and any("type" not in c for c in m.get("columns", [])):  # 0.1's ingest
        try:  # a footer read, for format-1 folders only
            schema = pq.read_schema(Path(path) / m["shards"][0]["path"])
            m["columns"] = [{"name": f.name, "type": str(f.type)} for f in schema]
        except (OSError, ValueError):
            pass  # a missing or damaged shard is named by whoever reads it
    return m


def manifest_sha256(path: str | os.PathLike) -> str:
    """sha256 of a dataset's manifest.json: names the exact dataset a later stage came from."""
    return sha256_file(Path(path) / MANIFEST)


def shard_paths(path: str | os.PathLike, manifest: dict | None = None) -> list[Path]:
    """Shard files of a finished dataset, in order."""
    m = load_manifest(path) if manifest is None else manifest
    return [Path(path) / s["path"] for s in m["shards"]]


def shard_file(path: str | os.PathLike, name: str) -> Path:
    """A shard of a dataset folder by its file name (``shard-00000.parquet``), either format."""
    new = Path(path) / DATA_DIR / name
    return new if new.exists() or not (Path(path) / name).exists() else Path(path) / name


def rejects_path(path: str | os.PathLike, manifest: dict | None = None) -> Path:
    """The rejects table of a finished dataset (``rejects/rejects.parquet``; 0.1: at the top)."""
    if manifest is None and (Path(path) / MANIFEST).exists():
        manifest = load_manifest(path)
    rej = (manifest or {}).get("rejects")
    if isinstance(rej, dict) and rej.get("path"):
        return Path(path) / rej["path"]
    new = Path(path) / REJECTS
    return (
        new if new.exists() or not (Path(path) / REJECTS_V1).exists() else Path(path) / REJECTS_V1
    )
