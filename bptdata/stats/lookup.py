"""The geometry behind a report's thumbnails: a kept row by position, a reject's mesh found in
the dataset that made its input or re-loaded from its file (safely, within limits)."""

from __future__ import annotations

import os
from pathlib import Path

import pyarrow.parquet as pq

from ..dataset import MANIFEST, load_manifest, read_rows, rows_of, shard_paths


def read_row(shard: str | os.PathLike, row: int, columns: list[str]) -> dict:
    """One row of a shard by position, reading only the row group that holds it."""
    rows = rows_of(read_rows(shard, row, row + 1, columns))
    if not rows:
        raise IndexError(f"{shard}: no row {row}")
    return rows[0]


def _input_roots(manifest: dict) -> list[Path]:
    """Existing paths named in a manifest's ``inputs`` (any nesting of strings, lists, dicts)."""
    found: list[Path] = []

    def walk(x):
        if isinstance(x, str):
            p = Path(x)
            if p.exists() and p not in found:
                found.append(p)
        elif isinstance(x, dict):
            for v in x.values():
                walk(v)
        elif isinstance(x, (list, tuple)):
            for v in x:
                walk(v)

    walk(manifest.get("inputs"))
    return found


def _find_in_dataset(dataset: Path, source: str, root: int | None = None):
    """(vertices, faces) of the row with ``source`` (and ``root``, when given and the dataset
    has the column) in a dataset folder, or None."""
    try:
        shards = shard_paths(dataset)
    except Exception:
        return None
    for shard in shards:
        pf = pq.ParquetFile(shard)
        by_root = root is not None and "root" in pf.schema_arrow.names
        t = pf.read(columns=["source", "root"] if by_root else ["source"])
        keys = t.column("source").to_pylist()
        want = source
        if by_root:
            keys, want = list(zip(keys, t.column("root").to_pylist())), (source, root)
        if want in keys:
            row = read_row(shard, keys.index(want), ["vertices", "faces"])
            return row["vertices"], row["faces"]
    return None


#: rejects of these stages are never re-loaded: the file did not load (safely) at ingest
NOT_RELOADED = ("discover", "load")
#: re-loading a rejected file refuses more faces than this (when the manifest sets no limit)
RELOAD_MAX_FACES = 2_000_000


def find_reject_geometry(
    dataset_dir: str | os.PathLike,
    source: str,
    stage: str = "filter",
    root: int | None = None,
    _depth: int = 0,
):
    """Geometry of a rejected input, for its thumbnail.

    Looks through what the dataset's manifest names as ``inputs``: a bptdata dataset among them
    (the meshes dataset a training dataset was made from) is searched for a row with this
    ``source`` and ``root``; an asset folder holding ``source`` (or a single input file of that
    name) has it re-loaded with :func:`bptdata.io.load.load_mesh_safe` and
    :func:`bptdata.quantize.preprocess` with the manifest's quantization settings. ``root``: the
    reject's input root (its ``root`` column); with it, only that one of a meshes dataset's
    inputs is looked in (two roots may hold the same relative path); None looks in each.
    Rejects of the ``discover`` and ``load`` stages are not re-loaded (they did not load, or
    not safely).

    Returns
    -------
    ((V, 3) vertices, (F, 3) faces) or ``(None, why)`` with a short reason for the page.
    """
    from ..io.load import load_mesh_safe
    from ..quantize import preprocess

    if stage in NOT_RELOADED:
        return None, f"rejected at {stage}: not re-loaded"
    try:
        manifest = load_manifest(dataset_dir)
    except Exception as exc:  # noqa: BLE001 - shown on the page
        return None, f"no manifest ({exc})"
    inputs = manifest.get("inputs")
    if root is not None and isinstance(inputs, list):  # a meshes dataset's input roots
        if not 0 <= root < len(inputs) or not isinstance(inputs[root], str):
            return None, f"the manifest names no input {root}"
        roots = [Path(inputs[root])] if Path(inputs[root]).exists() else []
    else:
        roots = _input_roots(manifest)
    if not roots:
        return None, "the manifest names no input folder that exists here"
    config = manifest.get("config") if isinstance(manifest.get("config"), dict) else {}
    quant = config.get("quantize", {}) if isinstance(config.get("quantize"), dict) else {}
    load_cfg = config.get("load", {}) if isinstance(config.get("load"), dict) else {}
    for folder in roots:
        if folder.is_dir() and (folder / MANIFEST).exists():
            if _depth >= 2:
                continue
            got = _find_in_dataset(folder, source, root)
            if got is not None:
                return got
            got = find_reject_geometry(folder, source, stage, root, _depth + 1)
            if got[0] is not None:
                return got
            continue
        path = folder / source if folder.is_dir() else folder
        if path.is_file() and (folder.is_dir() or folder.name == source):
            try:
                raw, _ = load_mesh_safe(path, load_cfg.get("max_faces") or RELOAD_MAX_FACES)
                q = preprocess(
                    raw.vertices,
                    raw.faces,
                    int(quant.get("bits", 7)),
                    bool(quant.get("drop_duplicate_faces", False)),
                )
            except Exception as exc:  # noqa: BLE001 - a reject may well not load
                return None, f"could not re-load {source}: {exc}"
            if len(q.faces) == 0:
                return None, "no faces left after quantization"
            return q.vertices, q.faces
    return None, "source file not found under the input folder(s)"
