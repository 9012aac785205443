"""Reading a dataset folder: shards checked against the manifest's sha256, rows as numpy or
:class:`~bptdata.record.MeshRecord`.

Each shard is checked once per process against the sha256 its manifest records, and a damaged
file is named with the command that remakes it. Where the files are: :mod:`.layout`.
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from ..errors import DatasetError
from ..record import MeshRecord
from ..schema import column_to_arrays
from .layout import (
    ROW_GROUP_ROWS,
    load_manifest,
    rejects_path,
    remake_hint,
    sha256_file,
    shard_paths,
)

#: shards verified in this process: (path, size, mtime_ns) -> sha256, so each file is hashed once
_VERIFIED: dict[tuple[str, int, int], str] = {}


def file_digest(p: Path) -> str | None:
    """sha256 of a file, hashed once per process while its size and mtime stay; None if absent."""
    try:
        st = p.stat()
    except FileNotFoundError:
        return None
    key = (str(p.resolve()), st.st_size, st.st_mtime_ns)
    if key not in _VERIFIED:
        _VERIFIED[key] = sha256_file(p)
    return _VERIFIED[key]


def verify_shard(path: str | os.PathLike, want: str, manifest: dict | None = None) -> None:
    """Check one shard file against the sha256 its manifest records (once per file and process).

    Raises
    ------
    DatasetError
        Naming the shard and what to do, when it is missing or its bytes differ.
    """
    p = Path(path)
    digest = file_digest(p)
    if digest is None:
        raise DatasetError(f"{p}: shard missing; {remake_hint(manifest)}")
    if digest != want:
        raise DatasetError(
            f"{p}: damaged (its sha256 is not the one manifest.json records); "
            f"{remake_hint(manifest)}"
        )


def verify_dataset(path: str | os.PathLike, manifest: dict | None = None) -> dict:
    """Check every shard (and the rejects table) of a dataset against its manifest's sha256;
    return the manifest. Raises :class:`DatasetError` naming the first damaged file."""
    m = load_manifest(path) if manifest is None else manifest
    for s in m["shards"]:
        verify_shard(Path(path) / s["path"], s.get("sha256"), m)
    rej = m.get("rejects")
    if isinstance(rej, dict) and rej.get("sha256"):
        verify_shard(rejects_path(path, m), rej["sha256"], m)
    return m


def damaged(path: str | os.PathLike, exc: Exception, manifest: dict | None = None) -> DatasetError:
    """The error for a Parquet file that failed to read: its name, the cause, what to do."""
    return DatasetError(f"{path}: damaged ({exc}); {remake_hint(manifest)}")


def read_rejects(path: str | os.PathLike) -> pa.Table:
    """The rejects table of a dataset folder (either format)."""
    p = rejects_path(path)
    try:
        return pq.read_table(p)
    except (OSError, pa.ArrowException) as exc:
        if isinstance(exc, OSError) and exc.errno is not None:
            raise
        raise damaged(p, exc) from None


#: numpy dtype of each array column as the readers return it
ARRAY_DTYPES = {
    "vertices": np.int16,
    "faces": np.int32,
    "points": np.float32,
    "normals": np.float32,
    "tokens": np.int64,
}


def columns_of(batch: pa.RecordBatch | pa.Table) -> dict[str, list]:
    """Each column of a batch as a list with one entry per row: numpy arrays for the array
    columns (``vertices``/``faces``/``points``/``normals`` as (N, 3), ``tokens`` as int64, dtypes
    from :data:`ARRAY_DTYPES`), Python scalars otherwise.

    The one Arrow-to-numpy conversion of the project: :func:`iter_records`, :func:`load_record`,
    stats, the report and the trainer all read rows through it.
    """
    cols = {}
    for name in batch.schema.names:
        col = batch.column(name)
        if isinstance(col, pa.ChunkedArray):
            col = col.combine_chunks()
        if pa.types.is_list(col.type) and pa.types.is_fixed_size_list(col.type.value_type):
            cols[name] = column_to_arrays(col, ARRAY_DTYPES.get(name))
        elif pa.types.is_list(col.type):
            # ``offsets`` honour a slice of the column; ``values`` is the whole child array
            offsets = col.offsets.to_numpy()
            flat = col.values.to_numpy(zero_copy_only=False)
            flat = flat.astype(ARRAY_DTYPES.get(name, flat.dtype), copy=False)
            cols[name] = [flat[offsets[i] : offsets[i + 1]] for i in range(len(col))]
        else:
            cols[name] = col.to_pylist()
    return cols


def rows_of(batch: pa.RecordBatch | pa.Table) -> list[dict]:
    """A batch's rows as dicts of numpy arrays and scalars (see :func:`columns_of`)."""
    cols = columns_of(batch)
    return [{name: values[i] for name, values in cols.items()} for i in range(batch.num_rows)]


#: the columns that are MeshRecord attributes; every other column goes into its ``metrics``
_RECORD_FIELDS = ("uid", "source", "root", "vertices", "faces", "tokens", "points", "normals")


def mesh_records(batch: pa.RecordBatch | pa.Table) -> list[MeshRecord]:
    """A batch of a meshes or training dataset as :class:`~bptdata.record.MeshRecord` objects
    (``root`` 0 when the batch has no such column; other columns in ``metrics``)."""
    return [
        MeshRecord(
            **{k: r[k] for k in _RECORD_FIELDS if k in r},
            metrics={k: v for k, v in r.items() if k not in _RECORD_FIELDS},
        )
        for r in rows_of(batch)
    ]


def iter_batches(
    path: str | os.PathLike, columns: list[str] | None = None, batch_rows: int = ROW_GROUP_ROWS
) -> Iterator[pa.RecordBatch]:
    """Stream a dataset's rows as Arrow record batches (memory bounded by ``batch_rows``).

    Each shard is checked against the manifest's sha256 before it is read (once per file and
    process), so a damaged shard raises :class:`DatasetError` naming it instead of bad rows.
    """
    m = load_manifest(path)
    for s in m["shards"]:
        shard = Path(path) / s["path"]
        if s.get("sha256"):
            verify_shard(shard, s["sha256"], m)
        try:
            yield from pq.ParquetFile(shard).iter_batches(batch_size=batch_rows, columns=columns)
        except pa.ArrowException as exc:
            raise damaged(shard, exc, m) from None


def iter_records(path: str | os.PathLike, columns: list[str] | None = None) -> Iterator[dict]:
    """Iterate a dataset's rows as dicts of numpy arrays and Python scalars.

    ``vertices`` and ``faces`` come back as (N, 3) int16 / int32 arrays, ``points`` and
    ``normals`` as (N, 3) float32, ``tokens`` as an int64 array; other columns as scalars.

    Example
    -------
    >>> for rec in iter_records("data/train", columns=["uid", "tokens"]):  # doctest: +SKIP
    ...     print(rec["uid"], rec["tokens"].shape)
    """
    for batch in iter_batches(path, columns):
        yield from rows_of(batch)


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


def iter_mesh_records(
    path: str | os.PathLike, columns: list[str] | None = None
) -> Iterator[MeshRecord]:
    """Iterate a dataset's rows as :class:`~bptdata.record.MeshRecord` (``columns`` must
    include ``uid``, ``source``, ``vertices`` and ``faces`` when given)."""
    for batch in iter_batches(path, columns):
        yield from mesh_records(batch)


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
            return rows_of(read_rows(shard, i, i + 1, columns))[0]
    raise KeyError(f"{path}: no row with uid {uid!r}")
