"""De-duplication: one uid, one kept row, the first in discovery order.

A mesh's uid is the hash of its canonical quantized mesh (:func:`bptdata.schema.mesh_uid`). A row
is a ``duplicate`` when a row of a lower unit, or an earlier row of its unit, has its uid; its
detail (:func:`duplicate_detail`) names the first copy in discovery order. Two places apply that
rule:

- a unit's child, before it writes, rejects the repeats inside the unit
  (:func:`drop_duplicates`);
- :func:`commit_units` walks the units in order at the end: a unit without copies of earlier
  units' rows is hard-linked into the output as it is, the others are rewritten without them
  (:func:`_rewrite_unit`), side by side in sandbox children.

Units finish in any order (big ones first, several workers), so only the commit knows what the
lower units hold; the bytes depend on the units' contents alone, never on the order they ran in.
"""

from __future__ import annotations

import os
import shutil
import time
from dataclasses import dataclass, replace
from pathlib import Path
from typing import NamedTuple

import pyarrow as pa
import pyarrow.parquet as pq

from ..dataset.layout import shard_name
from ..dataset.units import (
    DoneMarker,
    Unit,
    UnitResult,
    done_units,
    marker_path,
    write_marker,
    write_unit,
)
from ..dataset.write import arrow_without_pandas
from ..errors import pack_os_error, raise_packed
from ..record import MeshRecord, Reject
from ..run.child import memory_budget
from ..run.engine import run_units
from ..schema import MESHES_SCHEMA, METRIC_NAMES
from .config import Pipeline, load_pipeline
from .pool import ingest_pool, write_timeout
from .process import records_table


class KeptRow(NamedTuple):
    """A kept row of a staged unit, as the commit needs it: its uid and how a detail names it
    (:func:`source_label`)."""

    uid: str
    label: str


@dataclass
class StagedUnit:
    """What :func:`~bptdata.ingest.stage.ingest_unit` returns: the unit's done marker in the
    staging folder, and its kept rows in order (so the commit need not read the shard back)."""

    marker: DoneMarker
    rows: list[KeptRow]


@dataclass
class RewriteJob:
    """A staged unit to write into the output without the rows an earlier unit kept.

    ``dup_rows``: ``(row, detail)`` for each such row; ``kept``: uid -> the source kept for it,
    for the uids of the unit's own duplicate rejects (their details are renamed).
    """

    marker: DoneMarker
    dup_rows: list[tuple[int, str]]
    kept: dict[str, str]


def duplicate_detail(label: str) -> str:
    """A duplicate reject's detail: the first copy's :func:`source_label`."""
    return f"same quantized mesh as {label} (kept)"


def drop_duplicates(records: list[MeshRecord], roots: int, rejects: list[Reject]) -> list:
    """A unit's kept records without repeats inside the unit (added to ``rejects``)."""
    first: dict[str, str] = {}
    dups = []
    for j, r in enumerate(records):
        if r.uid in first:
            dups.append((j, duplicate_detail(first[r.uid])))
        else:
            first[r.uid] = source_label(r.source, r.root, roots)
    return _drop_duplicates(records, dups, rejects)


def _drop_duplicates(records: list[MeshRecord], dups: list[tuple], rejects: list[Reject]) -> list:
    """``records`` without the rows ``dups`` names (``(row, detail)``), which are added to
    ``rejects`` with their metrics as the shard would store them (float32)."""
    if not dups:
        return records
    picked = records_table([records[j] for j, _ in dups], meshes=False)
    rejects.extend(_duplicate_rejects(picked, [d for _, d in dups]))
    drop = {j for j, _ in dups}
    return [r for j, r in enumerate(records) if j not in drop]


def _as_written(table: pa.Table) -> pa.Table:
    """A shard read back, in one chunk, with the types :func:`records_table` gives, so that a
    rewrite writes the bytes a unit's child writes for the same rows.

    Parquet reads the list columns back with their items named ``element``, not ``item``;
    the layout is the same, so a view renames them without a copy.
    """
    cols = []
    for col, field in zip(table.columns, MESHES_SCHEMA):
        if col.type != field.type:
            col = pa.chunked_array([c.view(field.type) for c in col.chunks], field.type)
        cols.append(col)
    return pa.Table.from_arrays(cols, schema=MESHES_SCHEMA)


def reject_order(r: Reject) -> tuple:
    """A unit's rejects are stored in this order (input root, then source): the same
    whichever way a duplicate was found (by the unit's child, or by a rewrite)."""
    return (r.root, r.source, r.stage, r.reason)


#: the columns a duplicate's reject row keeps as its metrics
DUPLICATE_METRICS = ["uid", "num_vertices", "num_faces", *METRIC_NAMES, "file_sha256"]


def _duplicate_rejects(picked: pa.Table, details: list[str]) -> list[Reject]:
    """Rejects (stage ``dedup``) for the rows of ``picked``, one detail each."""
    out = []
    for r, detail in zip(
        picked.select(["source", "root", *DUPLICATE_METRICS]).to_pylist(), details
    ):
        metrics = {k: r[k] for k in DUPLICATE_METRICS}
        out.append(Reject(r["source"], "dedup", "duplicate", detail, metrics, r["root"]))
    return out


def _read(path: Path, columns: list[str] | None = None, threads: bool = True) -> pa.Table:
    """One Parquet file as a table (without the dataset layer, which costs more on small files)."""
    return pq.ParquetFile(path).read(columns=columns, use_threads=threads)


def _link(src: Path, dst: Path) -> None:
    tmp = dst.with_name(dst.name + ".tmp")
    if tmp.exists():
        tmp.unlink()
    try:
        os.link(src, tmp)
    except OSError:
        shutil.copyfile(src, tmp)
    os.replace(tmp, dst)


def _with_details(marker: DoneMarker, seen: dict[str, str]) -> DoneMarker:
    """``marker`` with each duplicate reject naming the source ``seen`` keeps for its uid."""
    rejects = []
    for r in marker.rejects:
        uid = r.metrics.get("uid") if r.stage == "dedup" else None
        if uid in seen:
            r = replace(r, detail=duplicate_detail(seen[uid]))
        rejects.append(r)
    return replace(marker, rejects=rejects)


def commit_units(
    out: Path,
    stage: Path,
    units: list[Unit],
    *,
    dedup: bool,
    rows: dict[int, list[KeptRow]] | None = None,
    final: dict[int, DoneMarker] | None = None,
    staged: dict[int, DoneMarker] | None = None,
    cfg: Pipeline | None = None,
    workers: int = 1,
    run: str = "ingest",
    roots: int = 1,
) -> dict[int, DoneMarker]:
    """Move staged units into ``out`` in unit order, rejecting later copies of a uid.

    A unit has already rejected the repeats inside it; here a row whose uid an earlier unit
    kept becomes a ``duplicate`` reject and its unit is rewritten. ``rows`` maps a unit index
    to its kept rows where this run staged the unit (:class:`StagedUnit`; ``roots`` is the
    number of input roots, for the labels); other staged units are read from their shard. ``final`` and ``staged``: the
    done markers of ``out`` and ``stage`` when the caller has them (else they are read).
    The rewrites run side by side, ``workers`` at a time, each in a sandbox child of this
    process's pool ``run`` (one that has written shards already: its allocator is warm).
    Returns the done markers of ``out``, by unit index.
    """
    rows = rows or {}
    final = dict(done_units(out) if final is None else final)
    staged = done_units(stage) if staged is None else staged
    seen: dict[str, str] = {}
    rewrites: list[Unit] = []  # units with rows an earlier unit kept, one RewriteJob each
    for u in units:
        i = u.index
        if i in final:
            if dedup and final[i].shard:
                for uid, label in _shard_rows(out / shard_name(i), roots):
                    seen.setdefault(uid, label)
            continue
        marker = staged[i]
        dup_rows = []
        if dedup and marker.shard:
            pairs = rows[i] if i in rows else _shard_rows(stage / shard_name(i), roots)
            for j, (uid, src) in enumerate(pairs):
                if uid in seen:
                    dup_rows.append((j, duplicate_detail(seen[uid])))
                else:
                    seen[uid] = src
        if not dup_rows:
            if marker.shard:
                (out / shard_name(i)).parent.mkdir(exist_ok=True)
                _link(stage / shard_name(i), out / shard_name(i))
            fixed = _with_details(marker, seen) if dedup else marker
            if fixed.rejects == marker.rejects:
                _link(marker_path(stage, i), marker_path(out, i))
            else:  # its child dropped copies of a source that an earlier unit's copy precedes
                write_marker(out, fixed)
            final[i] = fixed
            continue
        rewrites.append(Unit(i, [RewriteJob(marker, dup_rows, _kept_sources(marker, seen))]))
    if rewrites:
        cfg = cfg or load_pipeline("default")
        for m in run_units(
            _rewrite_job,
            rewrites,
            (str(out), str(stage), cfg, run),
            workers=workers,
            threads=True,
            on_abort=ingest_pool(cfg, run).stop,
            desc="dedup",
            unit="unit",
        ):
            final[m.unit] = m
    return final


def source_label(source: str, root: int, roots: int) -> str:
    """How a reject's detail names a file: ``source``, with its input root when there are
    several (``roots``), since two roots may hold the same relative path."""
    return source if roots <= 1 else f"{source} in input {root}"


def _shard_rows(path: Path, roots: int) -> list[KeptRow]:
    """The kept rows of a shard, as :class:`KeptRow` (:func:`source_label`)."""
    t = _read(path, ["uid", "source", "root"])
    src, root = t.column("source").to_pylist(), t.column("root").to_pylist()
    labels = map(source_label, src, root, [roots] * len(src))
    return [KeptRow(u, label) for u, label in zip(t.column("uid").to_pylist(), labels)]


def _kept_sources(marker: DoneMarker, seen: dict[str, str]) -> dict[str, str]:
    """uid -> the source kept for it, for the uids of a unit's in-unit duplicate rejects."""
    uids = (r.metrics.get("uid") for r in marker.rejects if r.stage == "dedup")
    return {u: seen[u] for u in uids if u in seen}


def _rewrite_job(unit: Unit, out: str, stage: str, cfg: Pipeline, run: str) -> DoneMarker:
    """Run :func:`_rewrite_unit` for the unit's one :class:`RewriteJob` in a sandbox child."""
    (job,) = unit.items
    args = (Path(out), Path(stage), unit.index, job.marker, job.dup_rows, job.kept)
    with ingest_pool(cfg, run).borrow() as box:
        res, _ = box.supervise(_rewrite_in_child, args, write_timeout(cfg))
    if res.status != "ok":
        raise RuntimeError(f"rewriting unit {unit.index}: {res.status}: {res.detail}")
    raise_packed(res.value)
    return res.value


def _rewrite_in_child(*args) -> DoneMarker | dict:
    *args, _progress = args
    memory_budget(0)  # bptdata's own work: no per-file limit
    arrow_without_pandas()
    try:
        return _rewrite_unit(*args)
    except OSError as exc:  # a full disk: sent back as itself, not as text
        return pack_os_error(exc)


def _rewrite_unit(
    out: Path, stage: Path, i: int, marker: DoneMarker, dup_rows: list[tuple], seen: dict
) -> DoneMarker:
    """Write staged unit ``i`` to ``out`` without its duplicate rows, which become rejects.

    ``seen``: uid -> the source kept for it (the first in discovery order), for the uids of
    the unit's in-unit repeats: one whose copy the unit kept is now a duplicate of an earlier
    unit's source, and its detail says so.
    """
    start = time.process_time()
    drop = {j for j, _ in dup_rows}
    n = marker.shard["rows"]
    # a unit left with no rows (a folder that repeats another) needs no meshes read back
    columns = None if len(drop) < n else ["source", "root", *DUPLICATE_METRICS]
    table = _read(stage / shard_name(i), columns, threads=False)  # a unit's: small
    rejects = _with_details(marker, seen).rejects
    # rows picked by slicing, not with pyarrow.compute (whose first use is slow to load)
    picked = pa.concat_tables([table.slice(j, 1) for j, _ in dup_rows])
    rejects += _duplicate_rejects(picked, [d for _, d in dup_rows])
    rejects.sort(key=reject_order)
    kept = [table.slice(j, 1) for j in range(n) if j not in drop]
    kept = _as_written(pa.concat_tables(kept).combine_chunks()) if kept else None
    cpu = dict(marker.cpu_s)  # the rewrite's CPU time is part of the commit's
    cpu["commit"] = cpu.get("commit", 0.0) + time.process_time() - start
    result = UnitResult(kept, rejects, cpu, marker.discovered)
    return write_unit(out, i, result, timer="commit")
