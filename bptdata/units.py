"""A stage's units on disk: each unit's shard, rejects and done marker, written atomically
(:func:`write_unit`), found again on resume (:func:`done_units`), and their counters merged."""

from __future__ import annotations

import hashlib
import json
import os
import sys
import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from .dataset import (
    ROW_GROUP_ROWS,
    file_digest,
)
from .errors import named
from .schema import REJECT_SCHEMA

UNITS_DIR = "_units"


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


def shard_name(index: int) -> str:
    return f"shard-{index:05d}.parquet"


def _done_path(out: Path, index: int) -> Path:
    return out / UNITS_DIR / f"{index:05d}.json"


_LISTS = (pa.types.is_list, pa.types.is_large_list, pa.types.is_fixed_size_list)


def arrow_without_pandas() -> None:
    """Spare a process of bptdata's own pyarrow's lazy ``import pandas`` (~0.25 s of CPU).

    The first ``pa.array`` of a process imports pandas, if installed, to recognise pandas
    input; bptdata never passes any. The import is made to fail once, which pyarrow remembers
    (``to_pandas`` and ``Table.from_pandas`` still import it when called). For processes that
    are bptdata's alone (sandbox children, the CLI), not a user's.
    """
    global _PANDAS_SPARED
    if _PANDAS_SPARED == os.getpid() or "pandas" in sys.modules:
        return
    sys.meta_path.insert(0, _NoPandas)
    try:
        pa.array([0])
    finally:
        sys.meta_path.remove(_NoPandas)
    _PANDAS_SPARED = os.getpid()


_PANDAS_SPARED = 0  # the process arrow_without_pandas ran in (a fork inherits pyarrow's state)


class _NoPandas:
    """An import hook under which ``import pandas`` fails."""

    @staticmethod
    def find_spec(name, path=None, target=None):
        if name == "pandas" or name.startswith("pandas."):
            raise ImportError("pandas not wanted in this process")
        return None


def _leaves(name: str, type_: pa.DataType) -> list[tuple[str, pa.DataType]]:
    """Parquet leaf column paths of an Arrow field (``faces.list.element.list.element``), typed."""
    if any(is_list(type_) for is_list in _LISTS):
        return _leaves(name + ".list.element", type_.value_type)
    if pa.types.is_struct(type_):
        return [p for f in type_ for p in _leaves(f"{name}.{f.name}", f.type)]
    return [(name, type_)]


def column_options(
    schema: pa.Schema, strings: bool = False
) -> tuple[dict[str, str], dict[str, str]]:
    """Per Parquet leaf: the compression, and the encoding where it is not the default.

    zstd for nested columns (meshes, tokens, points), where the bytes are, and their integer
    leaves delta-encoded (DELTA_BINARY_PACKED: sorted face indices and block-ordered
    coordinates become small deltas; about 25% faster to write and 5% smaller than plain +
    zstd). Scalar columns stay uncompressed: a shard's metric column holds a few dozen values,
    and each zstd column costs a compression context (about 0.08 ms). ``strings``: compress
    string columns too (the rejects table: long JSON details, many rows).
    """
    compression, encoding = {}, {}
    for f in schema:
        nested = pa.types.is_nested(f.type)
        text = strings and (pa.types.is_string(f.type) or pa.types.is_large_string(f.type))
        for path, leaf in _leaves(f.name, f.type):
            compression[path] = "zstd" if nested or text else "none"
            if nested and pa.types.is_integer(leaf):
                encoding[path] = "DELTA_BINARY_PACKED"
    return compression, encoding


def write_parquet_atomic(
    table: pa.Table,
    path: Path,
    row_group_size: int = ROW_GROUP_ROWS,
    use_dictionary: bool | list[str] = True,
    compress_strings: bool = False,
) -> str:
    """Write ``table`` to ``path`` through a temporary name and a rename (never half a file).

    ``use_dictionary`` as in :func:`pyarrow.parquet.write_table`; columns of unique values
    (float points, uids, per-mesh metrics) write faster without it; it is never used for the
    delta-encoded columns. Compression and encodings as :func:`column_options` says. Returns
    the file's sha256 (of the bytes written).
    """
    compression, encoding = column_options(table.schema, compress_strings)
    if use_dictionary is True:  # a column with an explicit encoding cannot also use one
        use_dictionary = [f.name for f in table.schema if not pa.types.is_nested(f.type)]
    elif use_dictionary:
        use_dictionary = [c for c in use_dictionary if c not in encoding]
    sink = pa.BufferOutputStream()
    pq.write_table(
        table,
        sink,
        row_group_size=row_group_size,
        compression=compression,
        column_encoding=encoding or None,
        write_statistics=False,
        store_schema=True,
        use_dictionary=use_dictionary,
    )
    data = sink.getvalue()
    write_bytes_atomic(data, path)
    return hashlib.sha256(data).hexdigest()


def write_bytes_atomic(data: bytes, path: Path) -> None:
    """Write ``data`` to ``path`` through a temporary name and a rename. A failed write (a
    full disk) removes its temporary file and raises the OSError with ``path`` named."""
    tmp = path.with_name(path.name + ".tmp")
    try:
        with open(tmp, "wb") as fh:
            fh.write(data)
    except OSError as exc:
        tmp.unlink(missing_ok=True)
        raise named(exc, path) from exc
    os.replace(tmp, path)


def write_json_atomic(obj, path: Path) -> None:
    write_bytes_atomic((json.dumps(obj, indent=2, sort_keys=True) + "\n").encode(), path)


def rejects_table(rows: list[dict]) -> pa.Table:
    """Reject rows (source, root, stage, reason, detail, metrics dict) as a table of
    REJECT_SCHEMA (``root`` 0 where a row has none)."""
    cols = {name: [] for name in REJECT_SCHEMA.names}
    for r in rows:
        cols["source"].append(str(r["source"]))
        cols["root"].append(int(r.get("root", 0)))
        cols["stage"].append(str(r["stage"]))
        cols["reason"].append(str(r["reason"]))
        cols["detail"].append(str(r.get("detail", "")))
        m = r.get("metrics") or {}
        cols["metrics"].append(m if isinstance(m, str) else json.dumps(jsonable(m), sort_keys=True))
    return pa.table(cols, schema=REJECT_SCHEMA)


def jsonable(obj):
    if isinstance(obj, dict):
        return {str(k): jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [jsonable(v) for v in obj]
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, float) and not np.isfinite(obj):
        return None
    return obj


def reject_rows(rows: list[dict]) -> list[dict]:
    """Reject rows as they are stored: the columns of REJECT_SCHEMA, metrics as JSON text."""
    out = []
    for r in rows:
        m = r.get("metrics") or {}
        out.append(
            {
                "source": str(r["source"]),
                "root": int(r.get("root", 0)),
                "stage": str(r["stage"]),
                "reason": str(r["reason"]),
                "detail": str(r.get("detail", "")),
                "metrics": m if isinstance(m, str) else json.dumps(jsonable(m), sort_keys=True),
            }
        )
    return out


def write_unit(
    out: str | os.PathLike,
    index: int,
    result: UnitResult,
    row_group_size: int = ROW_GROUP_ROWS,
    use_dictionary: bool | list[str] = False,
    timer: str | None = None,
) -> dict:
    """Write one unit's shard atomically, then its done marker (with the rejects); return it.

    ``timer``: a counter name under which the CPU seconds of this write are added to the
    marker's counters.
    """
    start = time.process_time()
    out = Path(out)
    (out / UNITS_DIR).mkdir(parents=True, exist_ok=True)
    shard = None
    rows = 0
    if result.table is not None and result.table.num_rows:
        rows = result.table.num_rows
        path = out / shard_name(index)
        digest = write_parquet_atomic(result.table, path, row_group_size, use_dictionary)
        shard = {"path": path.name, "rows": rows, "sha256": digest}
    rejects = reject_rows(result.rejects)
    counters = dict(result.counters)
    marker = {
        "unit": index,
        "discovered": result.discovered,
        "kept": rows,
        "rejected": len(rejects),
        "reasons": dict(sorted(Counter(r["reason"] for r in rejects).items())),
        "shard": shard,
        "counters": counters,
        "rejects": rejects,
    }
    if timer:
        counters[timer] = counters.get(timer, 0.0) + time.process_time() - start
    write_json_atomic(jsonable(marker), _done_path(out, index))
    return marker


def write_marker(out: str | os.PathLike, marker: dict) -> None:
    """Write a unit's done marker (as :func:`write_unit` does) for a shard already in place."""
    out = Path(out)
    (out / UNITS_DIR).mkdir(parents=True, exist_ok=True)
    write_json_atomic(jsonable(marker), _done_path(out, marker["unit"]))


def done_units(out: str | os.PathLike) -> dict[int, dict]:
    """Done markers of the units a previous run finished, by unit index.

    A unit whose shard is missing or no longer has the sha256 its marker records (truncated,
    a flipped byte) is left out, so a re-run redoes it: that is how the stage that made a
    damaged dataset repairs it.
    """
    d = Path(out) / UNITS_DIR
    found = {}
    if d.is_dir():
        for p in sorted(d.glob("[0-9]*.json")):
            try:
                m = json.loads(p.read_text())
            except (OSError, json.JSONDecodeError):
                continue  # torn marker: the unit runs again
            if isinstance(m, dict) and "unit" in m and "rejects" in m and _intact(out, m):
                found[int(m["unit"])] = m
    return found


def _intact(out: str | os.PathLike, marker: dict) -> bool:
    """Whether a done unit's shard (if it wrote one) is on disk with its recorded sha256."""
    shard = marker.get("shard")
    if not shard:
        return True
    digest = file_digest(Path(out) / shard["path"])
    return digest is not None and digest == shard.get("sha256")


def merged_counters(out: str | os.PathLike, markers: dict | None = None) -> dict:
    """Sum of every finished unit's additive counters (timings and the like)."""
    total: Counter = Counter()
    for m in (done_units(out) if markers is None else markers).values():
        total.update(
            {k: v for k, v in m.get("counters", {}).items() if isinstance(v, (int, float))}
        )
    return dict(total)
