"""Dataset folders on disk: numbered units written atomically, a rejects table, a manifest.

Layout of a dataset folder::

    shard-00000.parquet ...   kept rows, one shard per unit that kept any
    rejects.parquet           every rejected input with stage, reason, detail, metrics
    manifest.json             version, full configuration, inputs, counts, shards with sha256
    _units/                   per-unit done markers (JSON) and rejects; what a resume reads

A stage splits its input into :class:`Unit` s whose contents depend only on the input and the
configuration, never on the worker count. A unit's files are written under a temporary name and
renamed when complete, its done marker last, so a killed run re-run with the same arguments skips
finished units and produces the same bytes.
"""

from __future__ import annotations

import hashlib
import json
import os
from collections import Counter
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from .schema import REJECT_SCHEMA, column_to_arrays

UNITS_DIR = "_units"
MANIFEST = "manifest.json"
REJECTS = "rejects.parquet"
#: rows per Parquet row group: small enough for random access to one mesh
ROW_GROUP_ROWS = 64


@dataclass
class Unit:
    """A numbered slice of a stage's input (JSON-serializable ``items``)."""

    index: int
    items: list


@dataclass
class UnitResult:
    """What one unit produced: kept rows as a table, reject rows, and additive counters."""

    table: pa.Table | None
    rejects: list[dict] = field(default_factory=list)
    counters: dict = field(default_factory=dict)  # additive numbers, e.g. seconds per step
    discovered: int = 0


class DatasetError(Exception):
    """A dataset folder that cannot be read or resumed; the message says which and why."""


def sha256_file(path: str | os.PathLike, chunk: int = 1 << 20) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        while block := fh.read(chunk):
            h.update(block)
    return h.hexdigest()


def shard_name(index: int) -> str:
    return f"shard-{index:05d}.parquet"


def _done_path(out: Path, index: int) -> Path:
    return out / UNITS_DIR / f"{index:05d}.json"


def _rejects_path(out: Path, index: int) -> Path:
    return out / UNITS_DIR / f"rejects-{index:05d}.parquet"


def write_parquet_atomic(
    table: pa.Table,
    path: Path,
    row_group_size: int = ROW_GROUP_ROWS,
    use_dictionary: bool | list[str] = True,
) -> None:
    """Write ``table`` to ``path`` through a temporary name and a rename (never half a file).

    ``use_dictionary`` as in :func:`pyarrow.parquet.write_table`; columns of unique values
    (float points, uids) write faster and smaller without it.
    """
    tmp = path.with_name(path.name + ".tmp")
    pq.write_table(
        table,
        tmp,
        row_group_size=row_group_size,
        compression="zstd",
        write_statistics=False,
        store_schema=True,
        use_dictionary=use_dictionary,
    )
    os.replace(tmp, path)


def write_json_atomic(obj, path: Path) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(obj, indent=2, sort_keys=True) + "\n")
    os.replace(tmp, path)


def rejects_table(rows: list[dict]) -> pa.Table:
    """Reject rows (source, stage, reason, detail, metrics dict) as a table of REJECT_SCHEMA."""
    cols = {name: [] for name in REJECT_SCHEMA.names}
    for r in rows:
        cols["source"].append(str(r["source"]))
        cols["stage"].append(str(r["stage"]))
        cols["reason"].append(str(r["reason"]))
        cols["detail"].append(str(r.get("detail", "")))
        m = r.get("metrics") or {}
        cols["metrics"].append(
            m if isinstance(m, str) else json.dumps(_jsonable(m), sort_keys=True)
        )
    return pa.table(cols, schema=REJECT_SCHEMA)


def _jsonable(obj):
    if isinstance(obj, dict):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, float) and not np.isfinite(obj):
        return None
    return obj


def write_unit(
    out: str | os.PathLike,
    index: int,
    result: UnitResult,
    row_group_size: int = ROW_GROUP_ROWS,
    use_dictionary: bool | list[str] = True,
) -> dict:
    """Write one unit's shard and rejects atomically, then its done marker; return the marker."""
    out = Path(out)
    (out / UNITS_DIR).mkdir(parents=True, exist_ok=True)
    shard = None
    rows = 0
    if result.table is not None and result.table.num_rows:
        rows = result.table.num_rows
        path = out / shard_name(index)
        write_parquet_atomic(result.table, path, row_group_size, use_dictionary)
        shard = {"path": path.name, "rows": rows, "sha256": sha256_file(path)}
    rej = rejects_table(result.rejects)
    write_parquet_atomic(rej, _rejects_path(out, index))
    marker = {
        "unit": index,
        "discovered": result.discovered,
        "kept": rows,
        "rejected": len(result.rejects),
        "reasons": dict(sorted(Counter(r["reason"] for r in result.rejects).items())),
        "shard": shard,
        "counters": result.counters,
    }
    write_json_atomic(_jsonable(marker), _done_path(out, index))
    return marker


def done_units(out: str | os.PathLike) -> dict[int, dict]:
    """Done markers of the units a previous run finished, by unit index."""
    d = Path(out) / UNITS_DIR
    found = {}
    if d.is_dir():
        for p in sorted(d.glob("[0-9]*.json")):
            try:
                m = json.loads(p.read_text())
            except (OSError, json.JSONDecodeError):
                continue  # torn marker: the unit runs again
            found[int(m["unit"])] = m
    return found


def prepare_output(out: str | os.PathLike, fingerprint: dict) -> Path:
    """Create ``out`` or check that it holds a run of the same configuration (for resume).

    Raises
    ------
    DatasetError
        When ``out`` holds a run with another configuration or input.
    """
    out = Path(out)
    (out / UNITS_DIR).mkdir(parents=True, exist_ok=True)
    fp_path = out / UNITS_DIR / "run.json"
    want = _jsonable(fingerprint)
    if fp_path.exists():
        have = json.loads(fp_path.read_text())
        if have != want:
            raise DatasetError(
                f"{out}: holds a run with another configuration or input; "
                "use a new --out folder or delete this one"
            )
    else:
        write_json_atomic(want, fp_path)
    for tmp in out.glob("*.tmp"):
        tmp.unlink()  # leftovers of a killed run
    for tmp in (out / UNITS_DIR).glob("*.tmp"):
        tmp.unlink()
    return out


def finalize(out: str | os.PathLike, manifest: dict, num_units: int) -> dict:
    """Merge the units' markers and rejects into ``manifest.json`` and ``rejects.parquet``.

    ``manifest`` holds the stage's own keys (kind, version, config, inputs...); counts, shards
    and the rejects table are added here. Timings are not in the manifest, so its bytes are the
    same on every run.
    """
    out = Path(out)
    markers = done_units(out)
    missing = [i for i in range(num_units) if i not in markers]
    if missing:
        raise DatasetError(f"{out}: units {missing[:5]} not finished; re-run the same command")
    tables = [pq.ParquetFile(_rejects_path(out, i)).read() for i in range(num_units)]
    rej = pa.concat_tables(tables) if tables else rejects_table([])
    write_parquet_atomic(rej, out / REJECTS, row_group_size=4096)
    reasons: Counter = Counter()
    for m in markers.values():
        reasons.update(m["reasons"])
    shards = [markers[i]["shard"] for i in range(num_units) if markers[i]["shard"]]
    manifest = dict(manifest)
    manifest["counts"] = {
        "discovered": sum(m["discovered"] for m in markers.values()),
        "kept": sum(m["kept"] for m in markers.values()),
        "rejected": sum(m["rejected"] for m in markers.values()),
        "reasons": dict(sorted(reasons.items())),
    }
    manifest["shards"] = shards
    manifest["rejects"] = {
        "path": REJECTS,
        "rows": rej.num_rows,
        "sha256": sha256_file(out / REJECTS),
    }
    write_json_atomic(_jsonable(manifest), out / MANIFEST)
    return manifest


def merged_counters(out: str | os.PathLike) -> dict:
    """Sum of every finished unit's additive counters (timings and the like)."""
    total: Counter = Counter()
    for m in done_units(out).values():
        total.update(
            {k: v for k, v in m.get("counters", {}).items() if isinstance(v, (int, float))}
        )
    return dict(total)


# ---------------------------------------------------------------------------- reading


def load_manifest(path: str | os.PathLike) -> dict:
    """The manifest of a finished dataset folder."""
    p = Path(path) / MANIFEST
    if not p.exists():
        raise DatasetError(f"{path}: no {MANIFEST}; is it a bptdata dataset (finished run)?")
    return json.loads(p.read_text())


def manifest_sha256(path: str | os.PathLike) -> str:
    """sha256 of a dataset's manifest.json: names the exact dataset a later stage came from."""
    return sha256_file(Path(path) / MANIFEST)


def shard_paths(path: str | os.PathLike) -> list[Path]:
    """Shard files of a finished dataset, in order."""
    m = load_manifest(path)
    return [Path(path) / s["path"] for s in m["shards"]]


def read_rejects(path: str | os.PathLike) -> pa.Table:
    return pq.read_table(Path(path) / REJECTS)


_TRIPLE_COLUMNS = {
    "vertices": np.int16,
    "faces": np.int32,
    "points": np.float32,
    "normals": np.float32,
}


def iter_batches(
    path: str | os.PathLike, columns: list[str] | None = None, batch_rows: int = ROW_GROUP_ROWS
) -> Iterator[pa.RecordBatch]:
    """Stream a dataset's rows as Arrow record batches (memory bounded by ``batch_rows``)."""
    for shard in shard_paths(path):
        pf = pq.ParquetFile(shard)
        yield from pf.iter_batches(batch_size=batch_rows, columns=columns)


def iter_records(path: str | os.PathLike, columns: list[str] | None = None) -> Iterator[dict]:
    """Iterate a dataset's rows as dicts of numpy arrays and Python scalars.

    ``vertices`` and ``faces`` come back as (N, 3) int16 / int32 arrays, ``points`` and
    ``normals`` as (N, 3) float32, ``tokens`` as an int64 array; other columns as scalars.

    Example
    -------
    >>> for rec in iter_records("data/train", columns=["uid", "tokens"]):  # doctest: +SKIP
    ...     print(rec["uid"], rec["tokens"].shape)
    """
    yield from _records(iter_batches(path, columns))


def _records(batches) -> Iterator[dict]:
    """Record batches to per-row dicts of numpy arrays (see :func:`iter_records`)."""
    for batch in batches:
        cols = {}
        for name in batch.schema.names:
            col = batch.column(name)
            if name in _TRIPLE_COLUMNS:
                cols[name] = column_to_arrays(col, _TRIPLE_COLUMNS[name])
            elif pa.types.is_list(col.type):
                offsets = col.offsets.to_numpy()
                flat = col.values.to_numpy(zero_copy_only=False).astype(np.int64)
                cols[name] = [flat[offsets[i] : offsets[i + 1]] for i in range(len(col))]
            else:
                cols[name] = col.to_pylist()
        for i in range(batch.num_rows):
            yield {name: values[i] for name, values in cols.items()}


def read_rows(
    shard: str | os.PathLike, start: int, stop: int, columns: list[str] | None = None
) -> pa.Table:
    """Rows ``[start, stop)`` of one shard, reading only the row groups that hold them."""
    pf = pq.ParquetFile(shard)
    groups, first, pos = [], None, 0
    for g in range(pf.metadata.num_row_groups):
        n = pf.metadata.row_group(g).num_rows
        if pos + n > start and pos < stop:
            groups.append(g)
            first = pos if first is None else first
        pos += n
    if not groups:
        return (
            pf.schema_arrow.empty_table().select(columns)
            if columns
            else pf.schema_arrow.empty_table()
        )
    table = pf.read_row_groups(groups, columns=columns)
    return table.slice(start - first, stop - start)


def load_record(path: str | os.PathLike, uid: str, columns: list[str] | None = None) -> dict:
    """One row of a dataset by uid, as :func:`iter_records` gives it (random access).

    Scans only the ``uid`` column of each shard, then reads the one row group that holds the
    row (training shards keep row groups small for this).

    Raises
    ------
    KeyError
        When no row has this uid.
    """
    for shard in shard_paths(path):
        uids = pq.read_table(shard, columns=["uid"]).column("uid").to_pylist()
        if uid in uids:
            i = uids.index(uid)
            return next(_records(read_rows(shard, i, i + 1, columns).to_batches()))
    raise KeyError(f"{path}: no row with uid {uid!r}")
