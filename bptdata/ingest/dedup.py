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
from dataclasses import dataclass, field, replace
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
    sidecar_path,
    write_marker,
    write_unit,
)
from ..dataset.write import arrow_without_pandas
from ..errors import pack_os_error, raise_packed
from ..record import MeshRecord, Reject
from ..run.child import memory_budget
from ..run.engine import run_units
from ..schema import GROUP_FIELD, MESHES_SCHEMA, METRIC_NAMES, grouped_schema
from .config import Pipeline, load_pipeline
from .pool import ingest_pool, write_timeout
from .process import records_table

#: a near-duplicate reject's stage and reason (:mod:`bptdata.ingest.neardup`), and the name of
#: the unit file that holds its rows' signatures
NEAR_STAGE, NEAR_REASON, NEAR = "neardup", "near_duplicate", "near"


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
    for the uids of the unit's own duplicate rejects (their details are renamed);
    ``near_rows``: ``(row, detail, group)`` of its near-duplicates; ``groups``: the group of each
    row of its shard (None: as the shard holds them); ``committed``: the shard is the one in
    the output (a committed unit whose groups moved), not the staged one.
    """

    marker: DoneMarker
    dup_rows: list[tuple[int, str]]
    kept: dict[str, str]
    near_rows: list[tuple[int, str, str]] = field(default_factory=list)
    groups: list[str] | None = None
    committed: bool = False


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
    schema = grouped_schema(MESHES_SCHEMA, GROUP_FIELD.name in table.column_names)
    cols = []
    for col, f in zip(table.columns, schema):
        if col.type != f.type:
            col = pa.chunked_array([c.view(f.type) for c in col.chunks], f.type)
        cols.append(col)
    return pa.Table.from_arrays(cols, schema=schema)


def reject_order(r: Reject) -> tuple:
    """A unit's rejects are stored in this order (input root, then source): the same
    whichever way a duplicate was found (by the unit's child, or by a rewrite)."""
    return (r.root, r.source, r.stage, r.reason)


#: the columns a duplicate's reject row keeps as its metrics
DUPLICATE_METRICS = ["uid", "num_vertices", "num_faces", *METRIC_NAMES, "file_sha256"]


def _duplicate_rejects(
    picked: pa.Table, details: list[str], stage: str = "dedup", reason: str = "duplicate"
) -> list[Reject]:
    """Rejects (``duplicate``, or ``near_duplicate``) for the rows of ``picked``, one detail
    each."""
    out = []
    for r, detail in zip(
        picked.select(["source", "root", *DUPLICATE_METRICS]).to_pylist(), details
    ):
        metrics = {k: r[k] for k in DUPLICATE_METRICS}
        out.append(Reject(r["source"], stage, reason, detail, metrics, r["root"]))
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
    near=None,
) -> dict[int, DoneMarker]:
    """Move staged units into ``out`` in unit order, rejecting later copies of a uid.

    A unit has already rejected the repeats inside it; here a row whose uid an earlier unit
    kept becomes a ``duplicate`` reject and its unit is rewritten. ``rows`` maps a unit index
    to its kept rows where this run staged the unit (:class:`StagedUnit`; ``roots`` is the
    number of input roots, for the labels); other staged units are read from their shard.
    ``final`` and ``staged``: the done markers of ``out`` and ``stage`` when the caller has
    them (else they are read). ``near``: the near-duplicate step
    (:class:`bptdata.ingest.neardup.NearCommit`, None: none), which gives every unit's rows
    and decides over those exact de-duplication keeps, after it; a unit with near-duplicates,
    or rows grouped with another, is rewritten (a committed one too, where its groups moved).
    The rewrites run side by side, ``workers`` at a time, each in a sandbox child of this
    process's pool ``run`` (one that has written shards already: its allocator is warm).
    Returns the done markers of ``out``, by unit index.
    """
    rows = rows or {}
    final = dict(done_units(out) if final is None else final)
    staged = done_units(stage) if staged is None else staged
    seen: dict[str, str] = {}
    dups: dict[int, list[tuple[int, str]]] = {}  # unit -> (row, uid) of its exact copies
    uids: dict[int, list[str]] = {}  # unit -> its staged rows' uids (with ``near``)
    left: list[tuple[int, int]] = []  # (unit, row) exact de-duplication keeps (with ``near``)
    for u in units:
        i = u.index
        marker = final.get(i) or staged[i]
        if near is not None:
            pairs = near.rows(out if i in final else stage, i)
            uids[i] = [uid for uid, _ in pairs]
        elif not (dedup and marker.shard):
            continue
        elif i in final:
            pairs = _shard_rows(out / shard_name(i), roots)
        else:
            pairs = rows[i] if i in rows else _shard_rows(stage / shard_name(i), roots)
        for j, (uid, src) in enumerate(pairs):
            if dedup and uid in seen:
                dups.setdefault(i, []).append((j, uid))
            else:
                seen.setdefault(uid, src)
                left.append((i, j))
    groups, near_rows, renamed = near.decide(left) if near is not None else ({}, {}, {})
    seen.update(renamed)  # an exact copy of a near-duplicate names the row kept for both
    rewrites: list[Unit] = []  # units to rewrite, one RewriteJob each
    for u in units:
        i = u.index
        if i in final:
            if near is not None:  # its groups may have moved (a unit redone since: a retry)
                job = _regroup(out, i, final[i], uids[i], groups, near_rows)
                rewrites += [Unit(i, [job])] if job else []
            continue
        marker = staged[i]
        job = RewriteJob(marker, [(j, duplicate_detail(seen[u])) for j, u in dups.get(i, [])], {})
        if near is not None:  # its signatures first: the marker commits the unit
            _link(sidecar_path(stage, i, NEAR), sidecar_path(out, i, NEAR))
            _near_rows(job, i, uids[i], groups, near_rows)
        if not job.dup_rows and not job.near_rows and job.groups is None:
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
        job.kept = _kept_sources(marker, seen)
        rewrites.append(Unit(i, [job]))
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


def _near_rows(job: RewriteJob, i: int, uids: list[str], groups: dict, near_rows: dict) -> None:
    """Add to a staged unit's job its near-duplicate rows and, where any row's group is not
    its own uid (as its child wrote it), the group of each row."""
    left = [j for j in range(len(uids)) if (i, j) in groups]
    job.near_rows = [(j, near_rows[i, j], groups[i, j]) for j in left if (i, j) in near_rows]
    if any(groups[i, j] != uids[j] for j in left):
        job.groups = [groups.get((i, j), uid) for j, uid in enumerate(uids)]


def _regroup(
    out: Path, i: int, marker: DoneMarker, uids: list[str], groups: dict, near_rows: dict
) -> RewriteJob | None:
    """A committed unit's job where its rows' groups are no longer those its shard holds.

    Whether a row is a near-duplicate depends only on the rows before it in discovery order,
    which a resume never redoes while it keeps this unit; a group can move (a row read now
    joins two groups), and the unit is rewritten with it.
    """
    want = [groups[i, j] for j in range(len(uids)) if (i, j) in groups and (i, j) not in near_rows]
    have = _read(out / shard_name(i), ["group"]).column(0).to_pylist() if marker.shard else []
    if want == have:
        return None
    if len(want) != len(have):
        raise RuntimeError(
            f"unit {i} of {out}: {len(have)} rows where its signatures keep {len(want)}; "
            "delete the folder and run again"
        )
    return RewriteJob(marker, [], {}, groups=want, committed=True)


def _rewrite_job(unit: Unit, out: str, stage: str, cfg: Pipeline, run: str) -> DoneMarker:
    """Run :func:`_rewrite_unit` for the unit's one :class:`RewriteJob` in a sandbox child."""
    (job,) = unit.items
    args = (Path(out), Path(stage), unit.index, job)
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


def _rewrite_unit(out: Path, stage: Path, i: int, job: RewriteJob) -> DoneMarker:
    """Write unit ``i`` to ``out`` without its copies, which become rejects, and with the
    groups ``job`` gives.

    ``job.kept``: uid -> the source kept for it (the first in discovery order), for the uids of
    the unit's in-unit repeats: one whose copy the unit kept is now a duplicate of an earlier
    unit's source, and its detail says so.
    """
    start = time.process_time()
    marker = job.marker
    drops = [(job.dup_rows, "dedup", "duplicate"), (job.near_rows, NEAR_STAGE, NEAR_REASON)]
    drop = {j for rows, _, _ in drops for j, *_ in rows}
    n = marker.shard["rows"]
    # a unit left with no rows (a folder that repeats another) needs no meshes read back
    columns = None if len(drop) < n else ["source", "root", *DUPLICATE_METRICS]
    src = (out if job.committed else stage) / shard_name(i)
    table = _read(src, columns, threads=False)  # a unit's: small
    rejects = _with_details(marker, job.kept).rejects
    for rows, step, reason in drops:
        # rows picked by slicing, not with pyarrow.compute (whose first use is slow to load)
        if rows:
            picked = pa.concat_tables([table.slice(j, 1) for j, *_ in rows])
            found = _duplicate_rejects(picked, [d for _, d, *_ in rows], step, reason)
            if step == NEAR_STAGE:  # a near-duplicate's metrics name its group
                for r, (_, _, group) in zip(found, rows):
                    r.metrics["group"] = group
            rejects += found
    rejects.sort(key=reject_order)
    keep = [j for j in range(n) if j not in drop]
    kept = None
    if keep:
        kept = pa.concat_tables([table.slice(j, 1) for j in keep]).combine_chunks()
        if job.groups is not None:
            values = pa.array([job.groups[j] for j in keep], GROUP_FIELD.type)
            kept = kept.set_column(kept.schema.get_field_index("group"), GROUP_FIELD, values)
        kept = _as_written(kept)
    cpu = dict(marker.cpu_s)  # the rewrite's CPU time is part of the commit's
    cpu["commit"] = cpu.get("commit", 0.0) + time.process_time() - start
    result = UnitResult(kept, rejects, cpu, marker.discovered)
    return write_unit(out, i, result, timer="commit")
