"""Dataset folders on disk: numbered units written atomically, a rejects table, a manifest.

Layout of a dataset folder::

    shard-00000.parquet ...   kept rows, one shard per unit that kept any
    rejects.parquet           every rejected input with stage, reason, detail, metrics
    manifest.json             version, full configuration, inputs, counts, shards with sha256
    _units/                   per-unit done markers (JSON, with the unit's rejects); what a
                              resume reads

A stage splits its input into :class:`Unit` s whose contents depend only on the input and the
configuration, never on the worker count. A unit's files are written under a temporary name and
renamed when complete, its done marker last, so a killed run re-run with the same arguments skips
finished units and produces the same bytes.
"""

from __future__ import annotations

import hashlib
import json
import os
import sys
import threading
import time
from collections import Counter
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from .errors import named
from .record import MeshRecord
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
                "metrics": m if isinstance(m, str) else json.dumps(_jsonable(m), sort_keys=True),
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
    write_json_atomic(_jsonable(marker), _done_path(out, index))
    return marker


def write_marker(out: str | os.PathLike, marker: dict) -> None:
    """Write a unit's done marker (as :func:`write_unit` does) for a shard already in place."""
    out = Path(out)
    (out / UNITS_DIR).mkdir(parents=True, exist_ok=True)
    write_json_atomic(_jsonable(marker), _done_path(out, marker["unit"]))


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
    digest = _digest(Path(out) / shard["path"])
    return digest is not None and digest == shard.get("sha256")


def _check_writable_here(out: Path) -> None:
    """Refuse ``out`` unless it is missing, empty, or a folder bptdata has begun a run in.

    A run deletes its own leftovers (``*.tmp``) and writes shards beside what is there: in
    any other folder (the input's, a home folder) it would delete and mix a user's files.
    """
    if not out.exists():
        return
    if not out.is_dir():
        raise DatasetError(f"{out}: exists and is not a folder")
    if (out / UNITS_DIR / "run.json").is_file():
        return
    ours = out / UNITS_DIR  # a run killed before it wrote run.json leaves this only
    for entry in out.iterdir():
        if (
            entry == ours
            and entry.is_dir()
            and all(p.name == LOCK or p.name.endswith(".tmp") for p in entry.iterdir())
        ):
            continue
        raise DatasetError(
            f"{out}: is not empty and holds no bptdata run (no {UNITS_DIR}/run.json), e.g. "
            f"{entry.name}; give a new or empty folder"
        )


#: the lock file a run holds in ``OUT/_units`` while it writes ``OUT``
LOCK = "lock"


@contextmanager
def claim_output(out: str | os.PathLike) -> Iterator[Path]:
    """Hold ``out`` for one run: a missing, empty or bptdata folder, locked for the ``with``
    block (a POSIX lock on ``OUT/_units/lock``, and within this process a set of the folders
    held), so that a second run on it is refused instead of mixing the two; a lock file a
    killed run left is free again (the kernel drops the lock with the process).

    Raises
    ------
    DatasetError
        When ``out`` is another kind of folder or file, or another run holds it.
    """
    import fcntl

    out = Path(out)
    _check_writable_here(out)
    try:
        (out / UNITS_DIR).mkdir(parents=True, exist_ok=True)
    except (NotADirectoryError, FileExistsError) as exc:
        raise DatasetError(f"{out}: cannot be made a folder ({exc.strerror})") from None
    busy = DatasetError(
        f"{out}: another bptdata run is writing it; wait for it to end (or stop it) and run again"
    )
    key = os.path.realpath(out)
    with _CLAIMS_LOCK:  # a POSIX lock never conflicts within one process: this set does
        if key in _CLAIMS:
            raise busy
        _CLAIMS.add(key)
    try:
        fd = os.open(out / UNITS_DIR / LOCK, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o644)
        try:
            try:  # a POSIX record lock, which a forked child does not inherit (a flock's
                # would stay held by the run's sandbox children after the run)
                fcntl.lockf(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except OSError:
                raise busy from None
            yield out
        finally:
            os.close(fd)  # (the lock with it)
    finally:
        with _CLAIMS_LOCK:
            _CLAIMS.discard(key)


_CLAIMS: set[str] = set()  # the folders claim_output holds in this process
_CLAIMS_LOCK = threading.Lock()


#: what a run's fingerprint holds, as a refusal names it
_FINGERPRINT_PARTS = {
    "kind": "the kind of dataset",
    "stage": "the stage",
    "version": "the bptdata version",
    "columns": "the shard columns",
    "config": "the configuration (pipeline)",
    "inputs": "the input folders",
    "entries": "the input files (one added, removed, or changed in size or time)",
    "meshes_manifest_sha256": "the input meshes dataset",
}


def prepare_output(out: str | os.PathLike, fingerprint: dict, own: bool = False) -> Path:
    """Create ``out`` or check that it holds a run of the same configuration (for resume).

    ``own``: ``out`` is a folder of the run's own inside one it holds (ingest's stage, which a
    run killed while it removed it may leave without its run.json): not checked for being new,
    empty or bptdata's.

    Raises
    ------
    DatasetError
        When ``out`` holds a run with another configuration or input, or is a folder that is
        not empty and holds no bptdata run.
    """
    out = Path(out)
    if not own:
        _check_writable_here(out)
    (out / UNITS_DIR).mkdir(parents=True, exist_ok=True)
    fp_path = out / UNITS_DIR / "run.json"
    want = _jsonable(fingerprint)
    if fp_path.exists():
        try:
            have = json.loads(fp_path.read_text())
            if not isinstance(have, dict):
                raise ValueError("not a JSON object")
        except (OSError, UnicodeDecodeError, ValueError) as exc:  # JSONDecodeError too
            raise DatasetError(
                f"{fp_path}: unreadable ({exc}); delete {out} and run again"
            ) from None
        if have != want:
            keys = [k for k in {**have, **want} if have.get(k) != want.get(k)]
            what = ", ".join(_FINGERPRINT_PARTS.get(k, k) for k in keys) or "its fingerprint"
            raise DatasetError(
                f"{out}: holds a run with another configuration or input: it differs in "
                f"{what}; use a new --out folder or delete this one"
            )
    else:
        write_json_atomic(want, fp_path)
    for tmp in out.glob("*.tmp"):
        tmp.unlink()  # leftovers of a killed run
    for tmp in (out / UNITS_DIR).glob("*.tmp"):
        tmp.unlink()
    return out


def finalize(
    out: str | os.PathLike, manifest: dict, num_units: int, markers: dict | None = None
) -> dict:
    """Merge the units' markers into ``manifest.json`` and ``rejects.parquet``.

    ``manifest`` holds the stage's own keys (kind, version, config, inputs...); counts, shards
    and the rejects table are added here. Timings are not in the manifest, so its bytes are the
    same on every run. ``markers``: the done markers of ``out`` when the caller has them (else
    they are read).
    """
    out = Path(out)
    markers = done_units(out) if markers is None else markers
    missing = [i for i in range(num_units) if i not in markers]
    if missing:
        raise DatasetError(f"{out}: units {missing[:5]} not finished; re-run the same command")
    rej = rejects_table([r for i in range(num_units) for r in markers[i]["rejects"]])
    rejects_sha256 = write_parquet_atomic(
        rej, out / REJECTS, row_group_size=4096, compress_strings=True
    )
    reasons: Counter = Counter()
    for m in markers.values():
        reasons.update(m["reasons"])
    shards = [markers[i]["shard"] for i in range(num_units) if markers[i]["shard"]]
    names = {s["path"] for s in shards}
    for stale in out.glob("shard-*.parquet"):  # of a redone unit that keeps no row now
        if stale.name not in names:
            stale.unlink()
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
        "sha256": rejects_sha256,
    }
    write_json_atomic(_jsonable(manifest), out / MANIFEST)
    return manifest


def merged_counters(out: str | os.PathLike, markers: dict | None = None) -> dict:
    """Sum of every finished unit's additive counters (timings and the like)."""
    total: Counter = Counter()
    for m in (done_units(out) if markers is None else markers).values():
        total.update(
            {k: v for k, v in m.get("counters", {}).items() if isinstance(v, (int, float))}
        )
    return dict(total)


# ---------------------------------------------------------------------------- reading


#: what re-makes a damaged dataset of each kind: its stage, re-run with the same arguments
REMAKE = {
    "meshes": "re-run the bptdata ingest command that made it (it redoes the damaged unit)",
    "train": "re-run the bptdata tokenize command that made it (it redoes the damaged unit)",
}


def remake_hint(manifest: dict | None) -> str:
    """What to do about a damaged dataset folder: re-run the stage that made it."""
    kind = (manifest or {}).get("kind")
    return REMAKE.get(kind, "re-run the bptdata command that made it")


def load_manifest(path: str | os.PathLike) -> dict:
    """The manifest of a finished dataset folder.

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
    return m


def manifest_sha256(path: str | os.PathLike) -> str:
    """sha256 of a dataset's manifest.json: names the exact dataset a later stage came from."""
    return sha256_file(Path(path) / MANIFEST)


def shard_paths(path: str | os.PathLike) -> list[Path]:
    """Shard files of a finished dataset, in order."""
    m = load_manifest(path)
    return [Path(path) / s["path"] for s in m["shards"]]


#: shards verified in this process: (path, size, mtime_ns) -> sha256, so each file is hashed once
_VERIFIED: dict[tuple[str, int, int], str] = {}


def _digest(p: Path) -> str | None:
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
    digest = _digest(p)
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
        verify_shard(Path(path) / rej.get("path", REJECTS), rej["sha256"], m)
    return m


def damaged(path: str | os.PathLike, exc: Exception, manifest: dict | None = None) -> DatasetError:
    """The error for a Parquet file that failed to read: its name, the cause, what to do."""
    return DatasetError(f"{path}: damaged ({exc}); {remake_hint(manifest)}")


def read_rejects(path: str | os.PathLike) -> pa.Table:
    p = Path(path) / REJECTS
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
