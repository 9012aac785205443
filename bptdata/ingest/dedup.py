"""De-duplication: one uid, one kept row, the first in discovery order.

A mesh's uid is the hash of its canonical quantized mesh (:func:`bptdata.schema.mesh_uid`). Three
places find copies, with one rule (a row is a ``duplicate`` when a row of a lower unit, or an
earlier row of its unit, has its uid) and one detail (:func:`duplicate_detail`, naming the
first copy in discovery order):

- a unit's child, before it writes, rejects the repeats inside the unit and the copies that
  finished units of lower index hold (:func:`drop_duplicates`; the parent answers from
  :class:`EarlyDedup`);
- :class:`EarlyDedup` rewrites units ahead of the commit, while other units still run, when
  a unit finishes after a higher one holding copies of its rows;
- :func:`commit_units` walks the units in order at the end: a unit without copies is
  hard-linked into the output as it is, the others are rewritten (:func:`_rewrite_unit`, the
  same function as EarlyDedup's rewrites: the same bytes whichever way a copy was found).
"""

from __future__ import annotations

import json
import math
import os
import shutil
import threading
import time
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq

from ..dataset import (
    UNITS_DIR,
    Unit,
    UnitResult,
    arrow_without_pandas,
    done_units,
    shard_name,
    write_marker,
    write_unit,
)
from ..record import MeshRecord, Reject
from ..run.engine import run_units
from ..run.sandbox import memory_budget, no_forks
from ..schema import MESHES_SCHEMA, METRIC_NAMES
from .config import Pipeline, load_pipeline
from .pool import ingest_pool, write_timeout
from .process import records_table


def duplicate_detail(label: str) -> str:
    """A duplicate reject's detail: the first copy's :func:`source_label`."""
    return f"same quantized mesh as {label} (kept)"


def drop_duplicates(records: list[MeshRecord], roots: int, rejects: list, held=None) -> list:
    """A unit's kept records without repeats inside the unit, then without the rows whose
    uid ``held(uids)`` says a lower unit holds (uid -> its label); both become rejects."""
    first: dict[str, str] = {}
    dups = []
    for j, r in enumerate(records):
        if r.uid in first:
            dups.append((j, duplicate_detail(first[r.uid])))
        else:
            first[r.uid] = source_label(r.source, r.root, roots)
    records = _drop_duplicates(records, dups, rejects)
    found = held([r.uid for r in records]) if held is not None and records else None
    if found:  # copies that finished units below this one hold (EarlyDedup.held)
        dups = [
            (j, duplicate_detail(found[r.uid])) for j, r in enumerate(records) if r.uid in found
        ]
        records = _drop_duplicates(records, dups, rejects)
    return records


def _drop_duplicates(records: list[MeshRecord], dups: list[tuple], rejects: list) -> list:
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


def reject_order(row: dict) -> tuple:
    """A unit's reject rows are stored in this order (input root, then source): the same
    whichever way a duplicate was found (by the unit's child, or by a rewrite)."""
    return (row.get("root", 0), row["source"], row["stage"], row["reason"])


#: the columns a duplicate's reject row keeps as its metrics
DUPLICATE_METRICS = ["uid", "num_vertices", "num_faces", *METRIC_NAMES, "file_sha256"]


def _duplicate_rejects(picked: pa.Table, details: list[str]) -> list[dict]:
    """Reject rows (stage ``dedup``) for the rows of ``picked``, one detail each."""
    out = []
    for r, detail in zip(
        picked.select(["source", "root", *DUPLICATE_METRICS]).to_pylist(), details
    ):
        metrics = {k: r[k] for k in DUPLICATE_METRICS}
        out.append(Reject(r["source"], "dedup", "duplicate", detail, metrics, r["root"]).as_row())
    return out


def _read(path: Path, columns: list[str] | None = None, threads: bool = True) -> pa.Table:
    """One Parquet file as a table (without the dataset layer: 2-3x cheaper on small files)."""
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


class EarlyDedup:
    """Cross-unit duplicates found while units still run, and rewritten ahead of the commit.

    :meth:`add` takes each unit's kept ``(uid, label)`` rows as it finishes (in any order). A
    row whose uid a unit of lower index also holds is a duplicate whatever the units still
    running hold, so a unit's rows to drop only grow; when they do, the unit is rewritten
    without them (into ``stage/early/UNIT-ROWS``) while the other units run, instead of at the
    end. The commit takes such a rewrite when its rows to drop are the final ones
    (:meth:`take`): the bytes are those it would write itself (the same function of the same
    shard and rows), and only the reject details, which name the first copy in discovery
    order, are set then. The rewrites run one at a time in a thread of this process (bptdata
    reading its own shards: nothing to sandbox, and no extra child to start while the workers'
    children are busy), each under :func:`bptdata.run.sandbox.no_forks`: a child the workers start
    meanwhile (after a crash) waits, rather than inherit pyarrow's allocator locks taken; a
    queued rewrite takes the rows to drop when it starts, so a unit whose
    rows grow several times before then is rewritten once. While units below it still run, a
    unit is rewritten at most :attr:`AHEAD` times; once they are all done (``todo``: the unit
    indices this run stages; others count as done), once more if its rows grew since.
    """

    AHEAD = 2

    def __init__(self, stage: Path, todo=()):
        from concurrent.futures import ThreadPoolExecutor

        self.root = stage / "early"
        shutil.rmtree(self.root, ignore_errors=True)  # a killed run's, never read
        self.stage = stage
        self.first: dict[str, tuple[int, int, str]] = {}  # uid -> earliest (unit, row, source)
        self.drops: dict[int, dict[int, str]] = {}  # unit -> {row: source of an earlier copy}
        self.markers: dict[int, dict] = {}
        self.jobs: dict = {}  # unit -> the future of its latest rewrite
        self.queued: set[int] = set()  # units whose latest rewrite has not started
        self.latest: dict[int, Path] = {}  # unit -> the folder of its latest rewrite
        self.running = set(todo)  # units not finished yet
        self.started: dict[int, int] = {}  # unit -> rows its latest started rewrite drops
        self.count: dict[int, int] = {}  # unit -> rewrites while units below it ran
        self.lock = threading.Lock()
        self._clock = None
        self._done_cpu = 0.0  # of the rewrites finished, by their thread's clock
        self.executor = ThreadPoolExecutor(
            1, thread_name_prefix="bptdata-dedup", initializer=self._note_clock
        )

    def _note_clock(self) -> None:
        try:  # Linux; elsewhere cpu() counts the finished rewrites only
            self._clock = time.pthread_getcpuclockid(threading.get_ident())
        except (AttributeError, OSError):
            self._clock = None

    def cpu(self) -> float:
        """CPU seconds the rewrite thread has used so far, a rewrite in flight included."""
        if self._clock is not None:
            try:
                return time.clock_gettime(self._clock)
            except OSError:  # the thread is gone (after close)
                pass
        return self._done_cpu

    def add(self, marker: dict) -> None:
        """A unit this run staged: its marker, with the kept rows under ``"rows"``."""
        i = marker["unit"]
        grown = set()
        with self.lock:
            self.markers[i] = {k: v for k, v in marker.items() if k != "rows"}
            for j, (uid, src) in enumerate(marker["rows"]):
                prev = self.first.get(uid)
                if prev is None:
                    self.first[uid] = (i, j, src)
                elif prev[0] < i:
                    self.drops.setdefault(i, {})[j] = prev[2]
                    grown.add(i)
                else:  # this unit holds the earlier copy
                    self.drops.setdefault(prev[0], {})[prev[1]] = src
                    grown.add(prev[0])
                    self.first[uid] = (i, j, src)
            self.running.discard(i)
            lowest = min(self.running, default=math.inf)
            submit = []
            for u, drop in self.drops.items():
                if u in self.queued or self.started.get(u) == len(drop):
                    continue  # a queued rewrite will see the new rows when it starts
                if u < lowest:  # its rows are final
                    submit.append(u)
                elif u in grown and self.count.get(u, 0) < self.AHEAD:
                    self.count[u] = self.count.get(u, 0) + 1
                    submit.append(u)
            self.queued.update(submit)
        for u in sorted(submit):
            self.jobs[u] = self.executor.submit(self._rewrite, u)

    def held(self, i: int, uids: list[str]) -> dict[str, str]:
        """uid -> the source of its copy, for those of ``uids`` that a unit below ``i`` holds,
        of those this run finished (the question a unit's child asks before it writes)."""
        with self.lock:
            found = {}
            for uid in uids:
                prev = self.first.get(uid)
                if prev is not None and prev[0] < i:
                    found[uid] = prev[2]
            return found

    def _rewrite(self, i: int) -> tuple[frozenset, dict, Path]:
        with self.lock:
            self.queued.discard(i)
            drop = dict(self.drops[i])
            marker = self.markers[i]
            self.started[i] = len(drop)
        dup_rows = [(j, duplicate_detail(src)) for j, src in sorted(drop.items())]
        where = self.root / f"{i:05d}-{len(drop)}"
        start = time.thread_time()
        with no_forks():
            done = _rewrite_unit(where, self.stage, i, marker, dup_rows, {})
        self._done_cpu += time.thread_time() - start
        old, self.latest[i] = self.latest.get(i), where
        if old is not None:  # superseded: only the latest can be taken
            shutil.rmtree(old, ignore_errors=True)
        # its CPU is the thread's (cpu()), not the marker's
        return frozenset(drop), {**done, "counters": marker["counters"]}, where

    def take(self, i: int, drop: set[int]) -> tuple[dict, Path] | None:
        """The marker and folder of unit ``i`` rewritten without rows ``drop``, if it was."""
        fut = self.jobs.get(i)
        if fut is None:
            return None
        try:
            got, done, where = fut.result()
        except Exception:  # the commit rewrites it itself, and reports a failure then
            return None
        return (done, where) if got == drop else None

    def close(self) -> None:
        """Wait for the rewrite in flight (if any) and drop the queued ones."""
        self.executor.shutdown(wait=True, cancel_futures=True)


def _with_details(marker: dict, seen: dict[str, str]) -> dict:
    """``marker`` with each duplicate reject naming the source ``seen`` keeps for its uid."""
    rejects = []
    for r in marker["rejects"]:
        if r["stage"] == "dedup":
            uid = json.loads(r["metrics"]).get("uid")
            if uid in seen:
                r = {**r, "detail": duplicate_detail(seen[uid])}
        rejects.append(r)
    return {**marker, "rejects": rejects}


def commit_units(
    out: Path,
    stage: Path,
    units: list[Unit],
    *,
    dedup: bool,
    rows: dict | None = None,
    final: dict | None = None,
    staged: dict | None = None,
    cfg: Pipeline | None = None,
    workers: int = 1,
    run: str = "ingest",
    early: EarlyDedup | None = None,
    roots: int = 1,
) -> dict[int, dict]:
    """Move staged units into ``out`` in unit order, rejecting later copies of a uid.

    A unit has already rejected the repeats inside it; here a row whose uid an earlier unit
    kept becomes a ``duplicate`` reject and its unit is rewritten. ``rows`` maps a unit index
    to its kept rows' ``(uid, label)`` pairs where this run staged the unit (:func:`ingest_unit`
    returns them; the label is :func:`source_label` of the row, ``roots`` the number of input
    roots); other staged units are read from their shard. ``final`` and ``staged``: the
    done markers of ``out`` and ``stage`` when the caller has them (else they are read).
    The rewrites run side by side, ``workers`` at a time, each in a sandbox child of this
    process's pool ``run`` (one that has written shards already: its allocator is warm),
    except those ``early`` did already with the same rows to drop.
    Returns the done markers of ``out``, by unit index.
    """
    rows = rows or {}
    final = dict(done_units(out) if final is None else final)
    staged = done_units(stage) if staged is None else staged
    seen: dict[str, str] = {}
    rewrites: list[Unit] = []  # units with rows an earlier unit kept
    for u in units:
        i = u.index
        if i in final:
            if dedup and final[i]["shard"]:
                for uid, label in _shard_rows(out / shard_name(i), roots):
                    seen.setdefault(uid, label)
            continue
        marker = staged[i]
        dup_rows = []
        if dedup and marker["shard"]:
            pairs = rows[i] if i in rows else _shard_rows(stage / shard_name(i), roots)
            for j, (uid, src) in enumerate(pairs):
                if uid in seen:
                    dup_rows.append((j, duplicate_detail(seen[uid])))
                else:
                    seen[uid] = src
        if not dup_rows:
            if marker["shard"]:
                _link(stage / shard_name(i), out / shard_name(i))
            fixed = _with_details(marker, seen) if dedup else marker
            if fixed["rejects"] == marker["rejects"]:
                _link(stage / UNITS_DIR / f"{i:05d}.json", out / UNITS_DIR / f"{i:05d}.json")
            else:  # its child dropped copies of a source that an earlier unit's copy precedes
                write_marker(out, fixed)
            final[i] = fixed
            continue
        got = early.take(i, {j for j, _ in dup_rows}) if early is not None else None
        if got is not None:  # rewritten while the units ran: the same bytes
            done, where = got
            if done["shard"]:
                _link(where / shard_name(i), out / shard_name(i))
            final[i] = _with_details(done, seen)
            write_marker(out, final[i])
            continue
        rewrites.append(Unit(i, [(marker, dup_rows, _kept_sources(marker, seen))]))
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
            final[m["unit"]] = m
    return final


def source_label(source: str, root: int, roots: int) -> str:
    """How a reject's detail names a file: ``source``, with its input root when there are
    several (``roots``), since two roots may hold the same relative path."""
    return source if roots <= 1 else f"{source} in input {root}"


def _shard_rows(path: Path, roots: int) -> list[tuple[str, str]]:
    """The ``(uid, label)`` pairs of a shard's rows (:func:`source_label`)."""
    t = _read(path, ["uid", "source", "root"])
    src, root = t.column("source").to_pylist(), t.column("root").to_pylist()
    return list(zip(t.column("uid").to_pylist(), map(source_label, src, root, [roots] * len(src))))


def _kept_sources(marker: dict, seen: dict[str, str]) -> dict[str, str]:
    """uid -> the source kept for it, for the uids of a unit's in-unit duplicate rejects."""
    uids = (json.loads(r["metrics"]).get("uid") for r in marker["rejects"] if r["stage"] == "dedup")
    return {u: seen[u] for u in uids if u in seen}


def _rewrite_job(job: Unit, out: str, stage: str, cfg: Pipeline, run: str) -> dict:
    """Run :func:`_rewrite_unit` for ``job`` = Unit(i, [(marker, dup_rows, kept)]) in a child."""
    ((marker, dup_rows, kept),) = job.items
    args = (Path(out), Path(stage), job.index, marker, [tuple(d) for d in dup_rows], kept)
    with ingest_pool(cfg, run).borrow() as box:
        res, _ = box.supervise(_rewrite_in_child, args, write_timeout(cfg))
    if res.status != "ok":
        raise RuntimeError(f"rewriting unit {job.index}: {res.status}: {res.detail}")
    return res.value


def _rewrite_in_child(*args) -> dict:
    *args, _progress = args
    memory_budget(0)  # bptdata's own work: no per-file limit
    arrow_without_pandas()
    return _rewrite_unit(*args)


def _rewrite_unit(
    out: Path, stage: Path, i: int, marker: dict, dup_rows: list[tuple], seen: dict
) -> dict:
    """Write staged unit ``i`` to ``out`` without its duplicate rows, which become rejects.

    ``seen``: uid -> the source kept for it (the first in discovery order), for the uids of
    the unit's in-unit repeats: one whose copy the unit kept is now a duplicate of an earlier
    unit's source, and its detail says so.
    """
    start = time.process_time()
    drop = {j for j, _ in dup_rows}
    n = marker["shard"]["rows"]
    # a unit left with no rows (a folder that repeats another) needs no meshes read back
    columns = None if len(drop) < n else ["source", "root", *DUPLICATE_METRICS]
    table = _read(stage / shard_name(i), columns, threads=False)  # a unit's: small; its CPU
    # then is all in the calling thread (see EarlyDedup)
    rejects = _with_details(marker, seen)["rejects"]
    # rows picked by slicing, not with pyarrow.compute (whose first use costs ~0.2 s)
    picked = pa.concat_tables([table.slice(j, 1) for j, _ in dup_rows])
    rejects += _duplicate_rejects(picked, [d for _, d in dup_rows])
    rejects.sort(key=reject_order)
    kept = [table.slice(j, 1) for j in range(n) if j not in drop]
    kept = _as_written(pa.concat_tables(kept).combine_chunks()) if kept else None
    counters = dict(marker["counters"])  # the rewrite's CPU time is part of the commit's
    counters["commit"] = counters.get("commit", 0.0) + time.process_time() - start
    result = UnitResult(kept, rejects, counters, marker["discovered"])
    return write_unit(out, i, result, timer="commit")
