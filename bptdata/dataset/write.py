"""Writing a dataset's files: Parquet and JSON through a temporary name and a rename, so a
killed run never leaves half a file, with the column encodings that fix a shard's bytes."""

from __future__ import annotations

import hashlib
import json
import os
import sys
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from ..errors import named
from ..record import Reject
from ..schema import REJECT_SCHEMA
from .layout import ROW_GROUP_ROWS

_LISTS = (pa.types.is_list, pa.types.is_large_list, pa.types.is_fixed_size_list)


def arrow_without_pandas() -> None:
    """Spare a process of bptdata's own pyarrow's lazy ``import pandas`` (a costly import).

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
    coordinates become small deltas: faster to write and smaller than plain + zstd).
    Scalar columns stay uncompressed: a shard's metric column holds a few
    dozen values, not worth a compression context each. ``strings``: compress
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


def metrics_text(metrics: dict | str | None) -> str:
    """A reject's metrics as the table stores them: JSON text, keys sorted."""
    m = metrics or {}
    return m if isinstance(m, str) else json.dumps(jsonable(m), sort_keys=True)


def rejects_table(rejects: list[Reject]) -> pa.Table:
    """Rejects as a table of REJECT_SCHEMA (metrics as JSON text)."""
    cols = {name: [] for name in REJECT_SCHEMA.names}
    for r in rejects:
        cols["source"].append(str(r.source))
        cols["root"].append(int(r.root))
        cols["stage"].append(str(r.stage))
        cols["reason"].append(str(r.reason))
        cols["detail"].append(str(r.detail))
        cols["metrics"].append(metrics_text(r.metrics))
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
