"""``bptdata ingest``: folders of 3D assets to a curated, de-duplicated meshes dataset.

The stage of DESIGN.md section 1: discover files (sorted), then per file, in a supervised child
process, load safely, normalize + quantize + clean, measure and filter; then de-duplicate in the
order of discovery and write Parquet shards, a rejects table and a manifest.

Two passes keep the output deterministic for any worker count and across a kill and resume:

1. every unit (``files_per_unit`` consecutive discovered entries) is processed independently, in
   a sandbox child that also rejects the repeats inside the unit and writes it, atomically, to
   ``OUT/_stage`` (rows carry their uid); with several workers, one thread per worker
   supervises a child (the local engine) or a Ray task does (the Ray engine). Units run in
   index order, big ones first with several workers (:func:`_schedule`), and with the local
   engine, before it writes, a unit's child asks which of its rows finished units of lower
   index hold: it drops those itself (a copy in a unit of lower index makes a row a duplicate
   whatever the rest holds). Only units this run finished are asked about (those a resumed
   run finds done are read at the commit), and Ray tasks do not ask: their copies are found
   by rewrites;
2. the main process walks the units in order, keeps the first row of each uid and rejects later
   ones as ``duplicate``; a unit without such rows is hard-linked into ``OUT`` as it is (its
   marker rewritten where a duplicate's detail must name an earlier copy), the others are
   rewritten. Most rewrites are done before this pass, while other units still run
   (:class:`EarlyDedup`); the pass rewrites the others (side by side, in the sandbox
   children). A row dropped by its unit's child and one dropped by a rewrite give the same
   bytes, and every duplicate's detail names the first copy in discovery order. Then
   :func:`bptdata.dataset.finalize` writes the manifest and ``_stage`` is removed.

Example
-------
>>> from bptdata.ingest import ingest
>>> manifest = ingest(["assets/"], "data/meshes", pipeline="default", workers=2)  # doctest: +SKIP
>>> manifest["counts"]["kept"], manifest["counts"]["reasons"]  # doctest: +SKIP
"""

from __future__ import annotations

import errno
import functools
import hashlib
import importlib
import json
import math
import os
import shutil
import stat
import threading
import time
import uuid
from collections import Counter
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from .. import __version__
from ..dataset import (
    UNITS_DIR,
    DatasetError,
    Unit,
    UnitResult,
    arrow_without_pandas,
    claim_output,
    done_units,
    finalize,
    merged_counters,
    prepare_output,
    shard_name,
    write_marker,
    write_unit,
)
from ..io.load import LoadError, load_mesh_safe, precheck
from ..metrics import METRIC_FIELDS, METRIC_NAMES, measure
from ..quantize import preprocess
from ..record import MeshRecord, Reject
from ..run.engine import run_units
from ..run.sandbox import close_pool, memory_budget, no_forks, sandbox_pool
from ..schema import MESH_FIELDS, TRIPLE_I16, TRIPLE_I32, triples_column
from .config import DiscoverConfig, Pipeline, load_pipeline
from .filters import apply_filters

#: provenance columns after the metrics
SOURCE_FIELDS = [pa.field("file_sha256", pa.string())]  # sha256 of the input file's bytes
#: the columns of a meshes-dataset shard: schema.MESH_FIELDS, the metrics, provenance
MESHES_SCHEMA = pa.schema(MESH_FIELDS + METRIC_FIELDS + SOURCE_FIELDS)
STAGE_DIR = "_stage"
#: per-file timing counters (seconds), summed over a unit; ``parse`` is a part of ``load``
STAGES = ("precheck", "load", "parse", "quantize", "metrics", "filter", "hash", "write", "sandbox")
#: the EarlyDedup of each ingest() run in this process, by its sandbox pool's name
_EARLY: dict = {}


def mesh_uid(vertices: np.ndarray, faces: np.ndarray) -> str:
    """Hash of the canonical quantized mesh: blake2b-128 of its int16 vertices and int32 faces.

    Parameters
    ----------
    vertices : (V, 3) int
    faces : (F, 3) int
    """
    h = hashlib.blake2b(digest_size=16)
    v = np.ascontiguousarray(vertices, dtype="<i2")
    f = np.ascontiguousarray(faces, dtype="<i4")
    h.update(np.array([len(v), len(f)], dtype="<i8").tobytes())
    h.update(v.tobytes())
    h.update(f.tobytes())
    return h.hexdigest()


# ---------------------------------------------------------------------------- discover


def _has_extension(name: str, extensions: tuple[str, ...]) -> bool:
    low = name.lower()
    return any(low.endswith("." + e) for e in extensions)


def discover(
    roots: list[str], cfg: DiscoverConfig, max_file_bytes: int, exclude: tuple[str, ...] = ()
) -> tuple[list, str]:
    """Every entry under ``roots``, sorted, as unit items, and a fingerprint of what was seen.

    An item is ``[root_index, relative_posix_path, reason, detail]``: ``reason`` is ``""`` for
    a file to load, else why it is rejected without being opened (``unsupported_format``,
    ``not_a_file``, ``symlink_loop``, ``broken_symlink``, ``unsafe_reference``, ``empty_file``,
    ``too_large_file``, ``bad_filename``). Symlinked folders are not followed. Nothing under a
    root is skipped except the folders in ``exclude`` (real paths: the output folder).
    """
    items: list = []
    seen = hashlib.sha256()

    def add(ri, rel, reason="", detail="", st=None):
        items.append([ri, rel, reason, detail])
        seen.update(json.dumps([ri, rel, reason, st and (st.st_size, st.st_mtime_ns)]).encode())

    def visit_file(ri, root_real, path, rel, is_link):
        if is_link:
            try:
                real = os.path.realpath(path, strict=True)
            except OSError as exc:
                if exc.errno == errno.ELOOP:
                    return add(ri, rel, "symlink_loop", "symlink resolves to itself")
                return add(ri, rel, "broken_symlink", f"symlink target missing ({exc.strerror})")
            except RuntimeError:
                return add(ri, rel, "symlink_loop", "symlink resolves to itself")
            if os.path.commonpath([real, root_real]) != root_real:
                return add(ri, rel, "unsafe_reference", "symlink points outside the input root")
            if os.path.isdir(real):
                return add(ri, rel, "not_a_file", "symlink to a folder (not followed)")
        try:
            st = os.stat(path)
        except OSError as exc:
            return add(ri, rel, "load_error", f"cannot stat: {exc.strerror}")
        if not stat.S_ISREG(st.st_mode):
            return add(ri, rel, "not_a_file", "not a regular file (device, FIFO or socket)")
        if not _has_extension(rel, cfg.extensions):
            ext = os.path.splitext(rel)[1] or "(none)"
            return add(ri, rel, "unsupported_format", f"extension {ext} is not a mesh format", st)
        if st.st_size == 0:
            return add(ri, rel, "empty_file", "zero bytes", st)
        if st.st_size > max_file_bytes:
            return add(ri, rel, "too_large_file", f"{st.st_size} bytes > {max_file_bytes}", st)
        add(ri, rel, "", "", st)

    def walk(ri, root_real, folder, prefix):
        try:
            entries = sorted(os.scandir(folder), key=lambda e: e.name)
        except OSError as exc:
            return add(ri, prefix.rstrip("/") or ".", "load_error", f"cannot list: {exc.strerror}")
        for e in entries:
            rel = prefix + e.name
            try:
                rel.encode("utf-8")
            except UnicodeEncodeError:  # Parquet strings are UTF-8: say so, never crash
                safe = rel.encode("utf-8", "surrogateescape").decode("utf-8", "backslashreplace")
                add(ri, safe, "bad_filename", "the name is not valid UTF-8 (not read)")
                continue
            if e.is_symlink():
                visit_file(ri, root_real, e.path, rel, True)
            elif e.is_dir(follow_symlinks=False):
                if os.path.realpath(e.path) in exclude:
                    continue  # the dataset being written, inside an input folder
                if _has_extension(e.name, cfg.extensions):
                    add(ri, rel, "not_a_file", "a folder named like a mesh file")
                walk(ri, root_real, e.path, rel + "/")
            else:
                visit_file(ri, root_real, e.path, rel, False)

    for ri, root in enumerate(roots):
        if os.path.isdir(root):
            walk(ri, os.path.realpath(root), root, "")
        else:  # a single file given as SRC: its folder is the root
            folder = os.path.realpath(os.path.dirname(root))
            visit_file(ri, folder, root, os.path.basename(root), os.path.islink(root))
    return items, seen.hexdigest()


# ---------------------------------------------------------------------------- per file


def _reject(stage: str, reason: str, detail: str, metrics: dict | None = None, t=None) -> dict:
    return {
        "status": "reject",
        "stage": stage,
        "reason": reason,
        "detail": detail,
        "metrics": metrics or {},
        "t": t or {},
    }


def read_input(path: str, root: str | None, max_bytes: int) -> bytes:
    """The bytes of the input file ``path`` as it is now: the discovery's checks again, on the
    file opened (it may have been replaced since it was listed).

    With ``root`` (the input folder; None: not checked) the path is resolved and refused if it
    leads out (a symlink swapped in that points out is never opened), then opened as resolved
    without following a symlink, and what was opened is checked to be inside again (Linux's
    ``/proc/self/fd``: a folder swapped meanwhile). Opened without blocking (a FIFO put in its
    place would block the read until the timeout); then: a regular file, not empty, at most
    ``max_bytes``, read to one byte past that (a file that grew is refused, not read whole).

    Raises
    ------
    LoadError
        ``not_a_file``, ``unsafe_reference``, ``empty_file``, ``too_large_file`` (each
        "since it was listed") or ``load_error`` (it cannot be opened or read).
    """
    outside = LoadError(
        path, "unsafe_reference", "resolves outside the input root (replaced since it was listed)"
    )
    real, real_root = path, None
    if root is not None:  # resolved and checked before it is opened, then opened as resolved
        real, real_root = os.path.realpath(path), os.path.realpath(root)
        if os.path.commonpath([real, real_root]) != real_root:
            raise outside
    flags = os.O_RDONLY | getattr(os, "O_NONBLOCK", 0) | getattr(os, "O_CLOEXEC", 0)
    if root is not None:
        flags |= getattr(os, "O_NOFOLLOW", 0)  # no symlink swapped in meanwhile
    try:
        fd = os.open(real, flags)
    except OSError as exc:
        raise LoadError(path, "load_error", f"cannot read: {exc.strerror or exc}") from None
    try:
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode):
            raise LoadError(path, "not_a_file", "not a regular file (replaced since it was listed)")
        if real_root is not None:  # and what was opened is still inside (a folder swapped)
            try:
                opened = os.readlink(f"/proc/self/fd/{fd}")
            except OSError:
                opened = real
            if os.path.commonpath([opened, real_root]) != real_root:
                raise outside
        parts, size = [], 0
        while size <= max_bytes:
            part = os.read(fd, min(1 << 24, max_bytes + 1 - size))
            if not part:
                break
            parts.append(part)
            size += len(part)
    except OSError as exc:
        raise LoadError(path, "load_error", f"cannot read: {exc.strerror or exc}") from None
    finally:
        os.close(fd)
    if size == 0:
        raise LoadError(path, "empty_file", "zero bytes (emptied since it was listed)")
    if size > max_bytes:
        detail = f"more than {max_bytes} bytes (grown since it was listed)"
        raise LoadError(path, "too_large_file", detail)
    return parts[0] if len(parts) == 1 else b"".join(parts)


def process_file(path: str, cfg: Pipeline, root: str | None = None) -> dict:
    """Load, quantize, measure and filter one file (runs in the sandbox child).

    Returns ``{"status": "keep", uid, vertices, faces, metrics, t}`` or
    ``{"status": "reject", stage, reason, detail, metrics, t}``; ``t`` has CPU seconds per
    stage (CPU, not wall time, so that the figures mean something on a shared machine).
    ``load`` is reading the file (once: the header checks, the hash and trimesh use the same
    bytes), trimesh's own parse (``parse``, also given apart) and flattening the scene.
    ``root``: the input folder it was found in (:func:`read_input` checks it is still there).
    """
    clock = time.process_time
    t: dict = {}
    start = clock()
    try:
        data = read_input(path, root, cfg.load.max_file_bytes)
    except LoadError as exc:
        return _reject("load", exc.reason, exc.detail)
    read = clock() - start
    start = clock()
    try:
        precheck(path, cfg.load.max_faces, data)
    except LoadError as exc:
        return _reject("load", exc.reason, exc.detail)
    t["precheck"] = clock() - start
    start = clock()
    file_sha256 = hashlib.sha256(data).hexdigest()
    t["hash"] = clock() - start
    start = clock()
    try:
        raw, refused = load_mesh_safe(
            path, cfg.load.max_faces, False, t, data, cfg.load.max_file_bytes
        )
    except LoadError as exc:
        return _reject("load", exc.reason, exc.detail)
    except MemoryError:
        return _reject("load", "out_of_memory", "over the memory limit while loading")
    del data
    if refused and cfg.load.unsafe_reference == "reject":
        return _reject("load", "unsafe_reference", "refused: " + "; ".join(refused))
    t["load"] = read + clock() - start
    start = clock()
    try:
        q = preprocess(
            raw.vertices, raw.faces, cfg.quantize.bits, cfg.quantize.drop_duplicate_faces
        )
    except MemoryError:
        return _reject("quantize", "out_of_memory", "over the memory limit while quantizing", t=t)
    t["quantize"] = clock() - start
    if len(q.faces) == 0:
        return _reject(
            "quantize",
            "quantization_collapse",
            f"all {len(raw.faces)} faces degenerate at {cfg.quantize.bits} bits",
            t=t,
        )
    duplicates = len(raw.faces) - q.collapsed - len(q.faces)
    start = clock()
    try:
        m = measure(
            q.vertices,
            q.faces,
            raw.vertices,
            len(raw.faces),
            q.collapsed,
            duplicates,
            cfg.metrics.decimate_fraction,
            cfg.metrics.decimate_min_faces,
            cfg.metrics.topology,
            cfg.metrics.decimate_max_edge_cv,
        )
    except MemoryError:
        return _reject("metrics", "out_of_memory", "over the memory limit while measuring", t=t)
    except Exception as exc:  # a native metric library failing on odd input
        return _reject("metrics", "metrics_error", f"{type(exc).__name__}: {exc}", t=t)
    m["refused_references"] = len(refused)
    m["num_vertices"] = len(q.vertices)
    m["num_faces"] = len(q.faces)
    t["metrics"] = clock() - start
    start = clock()
    verdict = apply_filters(m, cfg.filters)
    t["filter"] = clock() - start
    start = clock()
    uid = mesh_uid(q.vertices, q.faces)
    m["file_sha256"] = file_sha256
    t["hash"] += clock() - start
    if verdict:
        return _reject("filter", verdict[0], verdict[1], m, t)
    return {
        "status": "keep",
        "uid": uid,
        "vertices": q.vertices,
        "faces": q.faces,
        "metrics": m,
        "t": t,
    }


def records_table(records: list[MeshRecord], meshes: bool = True) -> pa.Table | None:
    """Kept records as a table of :data:`MESHES_SCHEMA` (None when empty).

    ``meshes=False``: without the ``vertices`` and ``faces`` columns (a duplicate's reject
    keeps only the others).
    """
    if not records:
        return None
    cols = {
        "uid": pa.array([r.uid for r in records], pa.string()),
        "source": pa.array([r.source for r in records], pa.string()),
        "root": pa.array([r.root for r in records], pa.int32()),
    }
    if meshes:
        cols["vertices"] = triples_column([r.vertices for r in records], TRIPLE_I16)
        cols["faces"] = triples_column([r.faces for r in records], TRIPLE_I32)
    cols["num_vertices"] = pa.array([len(r.vertices) for r in records], pa.int32())
    cols["num_faces"] = pa.array([len(r.faces) for r in records], pa.int32())
    for f in METRIC_FIELDS + SOURCE_FIELDS:
        cols[f.name] = pa.array([r.metrics[f.name] for r in records], f.type, from_pandas=True)
    if not meshes:
        return pa.table(cols)
    return pa.table(cols, schema=MESHES_SCHEMA)


def _preload(cfg: Pipeline) -> tuple[str, ...]:
    """Native modules the sandbox child needs (imported before its memory limit applies)."""
    return ("fast_simplification",) + (("pymeshlab",) if cfg.metrics.topology else ())


def _pool(cfg: Pipeline, run: str = "ingest", create: bool = True):
    """The sandbox pool of ``run`` in this process, with ``cfg``'s memory limit and modules.

    ``create=False``: None when this process has no such pool (a Ray worker, a direct call).
    """
    return sandbox_pool(run, cfg.load.max_memory_mb, _preload(cfg), create)


def write_timeout(cfg: Pipeline) -> float:
    """Seconds a unit's write or a rewrite may take: bptdata's own work, not a file's.

    ``load.timeout_s`` is a budget per file; writing a unit of big meshes can take longer, so it
    gets ten times that and at least 10 minutes, which only a stuck disk should reach.
    """
    return max(600.0, 10.0 * cfg.load.timeout_s)


def ingest_unit(
    unit: Unit,
    stage: str,
    roots: list[str],
    cfg: Pipeline,
    work=process_file,
    run: str = "ingest",
) -> dict:
    """Process one unit's files and write them to the staging dataset ``stage`` (engine fn).

    The whole unit runs in this thread's sandbox child (:func:`_unit_in_child`): ``work(path,
    cfg, root)`` for each file (:func:`process_file`; ``root``: its input folder), then the
    unit's shard and marker, so that no mesh crosses a pipe. The child reports each file before starting it; a crash or hang costs
    that file (``crashed``, ``timeout``): the unit runs again in a fresh child with the file
    marked, the others giving the same results. Returns the done marker, plus the kept rows'
    ``(uid, label)`` pairs (:func:`source_label`) for the commit. The child comes from this
    process's sandbox pool ``run`` (:func:`bptdata.sandbox.sandbox_pool`). Before it writes,
    the child asks which of its rows a finished unit of lower index holds (the run's
    :class:`EarlyDedup`, where ``ingest`` runs in this process) and drops them as duplicates,
    as a rewrite would, so that the unit needs none for them.

    Raises
    ------
    RuntimeError
        When the unit's own code (not a file's) fails or dies, e.g. writing the shard.
    """
    failed: dict[int, tuple[str, str]] = {}  # unit item -> (crashed or timeout, detail)
    n = len(unit.items)

    def timeout(step: int | None) -> float:  # files get their budget; starting and writing
        return cfg.load.timeout_s if step is not None and step < n else write_timeout(cfg)

    while True:
        args = (unit, stage, roots, cfg, work, failed)
        # the run's pool where ingest() made one here; else (a Ray worker) the process's own
        pool = _pool(cfg, run, create=False) or _pool(cfg)
        early = _EARLY.get(run)  # where ingest() runs here: the copies units below hold
        answer = None if early is None else functools.partial(early.held, unit.index)
        with pool.borrow() as box:
            out, step = box.supervise(
                _unit_in_child, args, timeout, cfg.load.timeout_s, answer=answer
            )
        if out.status == "ok":
            return out.value
        writing = step == len(unit.items)
        if out.status in ("timeout", "crashed") and step is not None and not writing:
            if step not in failed:
                failed[step] = (out.status, out.detail)
                continue
        where = "writing it" if writing else f"at item {step}"
        raise RuntimeError(f"ingest unit {unit.index}: {out.status} {where}: {out.detail}")


def _unit_in_child(
    unit: Unit, stage: str, roots: list[str], cfg: Pipeline, work, failed: dict, progress
) -> dict:
    """The body of :func:`ingest_unit`, in the sandbox child; ``failed`` files are not run.

    Each file gets ``load.max_memory_mb`` beyond what the child holds when the file starts; the
    unit's write, bptdata's own work, runs without that limit. ``progress.ask`` (where the
    parent answers) gives the uids of the unit's rows that finished units below it hold, with
    the source of that copy: those rows are duplicates whatever runs later, and are written
    as :func:`_rewrite_unit` would write them.
    """
    records: list[MeshRecord] = []
    rejects: list[dict] = []
    t: Counter = Counter()
    for root_i, rel, reason, detail in unit.items:
        if reason:
            rejects.append(Reject(rel, "discover", reason, detail, root=root_i).as_row())
    for k, (root_i, rel, reason, _) in enumerate(unit.items):
        if reason:
            continue
        progress(k)
        if k in failed:
            status, detail = failed[k]
            rejects.append(Reject(rel, "load", status, detail, root=root_i).as_row())
            continue
        t["files"] += 1
        start = time.process_time()
        memory_budget(cfg.load.max_memory_mb)
        t["sandbox"] += time.process_time() - start  # the child's own cost per file
        try:
            res = work(os.path.join(roots[root_i], rel), cfg, roots[root_i])
        except MemoryError:  # escaped the per-step handlers
            detail = "MemoryError: over the memory limit"
            rejects.append(Reject(rel, "load", "out_of_memory", detail, root=root_i).as_row())
            continue
        except Exception as exc:
            detail = f"{type(exc).__name__}: {exc}"
            rejects.append(Reject(rel, "load", "internal_error", detail, root=root_i).as_row())
            continue
        t.update(res["t"])
        if res["status"] == "keep":
            records.append(
                MeshRecord(
                    res["uid"], rel, res["vertices"], res["faces"], res["metrics"], root=root_i
                )
            )
        else:
            reject = Reject(rel, res["stage"], res["reason"], res["detail"], res["metrics"], root_i)
            rejects.append(reject.as_row())
    progress(len(unit.items))  # writing
    memory_budget(0)
    arrow_without_pandas()
    start = time.process_time()
    if cfg.dedup.enabled:  # repeats inside the unit, then copies that finished lower units hold
        first: dict[str, str] = {}
        dups = []
        for j, r in enumerate(records):
            if r.uid in first:
                dups.append((j, f"same quantized mesh as {first[r.uid]} (kept)"))
            else:
                first[r.uid] = source_label(r.source, r.root, len(roots))
        records = _drop_duplicates(records, dups, rejects)
        ask = getattr(progress, "ask", None)
        held = ask([r.uid for r in records]) if ask is not None and records else None
        if held:  # copies that finished units below this one hold (EarlyDedup.held)
            dups = [
                (j, f"same quantized mesh as {held[r.uid]} (kept)")
                for j, r in enumerate(records)
                if r.uid in held
            ]
            records = _drop_duplicates(records, dups, rejects)
    rejects.sort(key=_reject_order)
    table = records_table(records)
    t["write"] += time.process_time() - start
    counters = {k: float(v) for k, v in sorted(t.items())}
    result = UnitResult(table, rejects, counters, len(unit.items))
    marker = write_unit(stage, unit.index, result, timer="write")
    # for the commit pass, not on disk: the kept rows' uids and sources (as details name
    # them), so that it need not read them back from the shard
    labels = [source_label(r.source, r.root, len(roots)) for r in records]
    return {**marker, "rows": [(r.uid, label) for r, label in zip(records, labels)]}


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


def _reject_order(row: dict) -> tuple:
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


# ---------------------------------------------------------------------------- dedup + commit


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
    children are busy), each under :func:`bptdata.sandbox.no_forks`: a child the workers start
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
        dup_rows = [(j, f"same quantized mesh as {src} (kept)") for j, src in sorted(drop.items())]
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
                r = {**r, "detail": f"same quantized mesh as {seen[uid]} (kept)"}
        rejects.append(r)
    return {**marker, "rejects": rejects}


def commit_units(
    out: Path,
    stage: Path,
    units: list[Unit],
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
                    dup_rows.append((j, f"same quantized mesh as {seen[uid]} (kept)"))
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
            on_abort=_pool(cfg, run).stop,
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
    with _pool(cfg, run).borrow() as box:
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
    rejects = []
    for r in marker["rejects"]:
        if r["stage"] == "dedup":
            uid = json.loads(r["metrics"]).get("uid")
            if uid in seen:
                r = {**r, "detail": f"same quantized mesh as {seen[uid]} (kept)"}
        rejects.append(r)
    # rows picked by slicing, not with pyarrow.compute (whose first use costs ~0.2 s)
    picked = pa.concat_tables([table.slice(j, 1) for j, _ in dup_rows])
    rejects += _duplicate_rejects(picked, [d for _, d in dup_rows])
    rejects.sort(key=_reject_order)
    kept = [table.slice(j, 1) for j in range(n) if j not in drop]
    kept = _as_written(pa.concat_tables(kept).combine_chunks()) if kept else None
    counters = dict(marker["counters"])  # the rewrite's CPU time is part of the commit's
    counters["commit"] = counters.get("commit", 0.0) + time.process_time() - start
    result = UnitResult(kept, rejects, counters, marker["discovered"])
    return write_unit(out, i, result, timer="commit")


# ---------------------------------------------------------------------------- the stage


def _unit_bytes(unit: Unit, roots: list[str]) -> int:
    """Bytes of the files a unit will load (its expected cost)."""
    total = 0
    for root_i, rel, reason, _ in unit.items:
        if not reason:
            root = roots[root_i]
            try:
                total += os.path.getsize(os.path.join(root, rel) if os.path.isdir(root) else root)
            except OSError:
                pass
    return total


def _schedule(todo: list[Unit], roots: list[str], workers: int) -> list[Unit]:
    """The order to run units in (the output does not depend on it).

    Index order, so that a unit's child finds the copies that units below it hold already
    done, and drops them itself (:meth:`EarlyDedup.held`); a unit that finishes before a lower
    one holding a copy of its rows has to be rewritten. With several workers, the units over a
    quarter of one worker's share of the bytes to read run first, largest first: started
    late, such a unit would be left running alone at the end. With under four units per
    worker a unit of average size is over that: the order then tends to largest first, where
    balance matters most.
    """
    ordered = sorted(todo, key=lambda u: u.index)
    if workers <= 1:
        return ordered
    size = {u.index: _unit_bytes(u, roots) for u in todo}
    cut = sum(size.values()) / (4 * workers)
    big = sorted((u for u in ordered if size[u.index] > cut), key=lambda u: -size[u.index])
    return big + [u for u in ordered if size[u.index] <= cut]


def ingest(
    sources: list[str | os.PathLike],
    out: str | os.PathLike,
    pipeline: str | os.PathLike | Pipeline = "default",
    workers: int = 1,
    engine: str = "local",
    address: str | None = None,
) -> dict:
    """Ingest every file under ``sources`` into the meshes dataset ``out``; return the manifest.

    Parameters
    ----------
    sources : list of path-like
        Folders (walked recursively, sorted) or single files.
    out : path-like
        Dataset folder; re-running the same command resumes and skips finished units.
    pipeline : str, path-like or Pipeline
        A preset name (``default``, ``reference``), a TOML path, or a resolved configuration.
    workers : int
        Parallel unit workers (each with its own sandbox child).
    engine, address : str
        ``local`` process pool or ``ray`` (``address`` of the cluster).

    Returns
    -------
    dict
        The manifest (``counts`` with ``discovered``, ``kept``, ``rejected`` and ``reasons``;
        ``shards`` with rows and sha256), plus ``timings`` (seconds per stage, not on disk).

    Raises
    ------
    FileNotFoundError
        When a source does not exist.
    bptdata.dataset.DatasetError
        When ``out`` holds a run with another configuration or input.
    """
    cfg = pipeline if isinstance(pipeline, Pipeline) else load_pipeline(pipeline)
    roots = []
    for s in sources:
        if not os.path.lexists(s):
            raise FileNotFoundError(f"{s}: no such file or folder")
        try:
            os.fsdecode(s).encode("utf-8")
        except UnicodeEncodeError:  # the manifest (JSON) and the shards (UTF-8) name it
            raise DatasetError(
                f"{os.fsdecode(s)!r}: the input path is not valid UTF-8; rename it"
            ) from None
        roots.append(os.path.abspath(s))
    out_real = os.path.realpath(out)
    for s in roots:
        real = os.path.realpath(s)
        if os.path.commonpath([real, out_real]) == out_real:
            raise DatasetError(
                f"--out {out} is an input folder or holds one ({s}): give a folder outside "
                "the inputs (one inside an input folder is fine: it is not read as input)"
            )
    exclude = (out_real,)
    items, seen = discover(roots, cfg.discover, cfg.load.max_file_bytes, exclude)
    n = cfg.discover.files_per_unit
    units = [Unit(k // n, items[k : k + n]) for k in range(0, len(items), n)]
    config = cfg.to_dict()
    fingerprint = {
        "kind": "meshes",
        "version": __version__,  # a resume never mixes units of two bptdata versions
        "columns": MESHES_SCHEMA.names,  # nor two layouts of a shard
        "config": config,
        "inputs": roots,
        "entries": seen,
    }
    with claim_output(out):  # one run at a time writes a folder
        out = prepare_output(out, fingerprint)
        stage = prepare_output(out / STAGE_DIR, fingerprint, own=True)
        final, staged = done_units(out), done_units(stage)
        todo = [u for u in units if u.index not in final and u.index not in staged]
        todo = _schedule(todo, roots, workers)  # the output does not depend on the order
        for name in _preload(cfg):  # once here, so every forked worker and child has them
            importlib.import_module(name)
        run = f"ingest-{uuid.uuid4().hex}"  # this call's sandbox pool: other runs keep theirs
        pool = _pool(cfg, run)
        folders = [r if os.path.isdir(r) else os.path.dirname(r) for r in roots]
        dedup = cfg.dedup.enabled
        early = EarlyDedup(stage, [u.index for u in todo]) if dedup else None
        if early is not None:
            _EARLY[run] = early
        start, cpu = time.perf_counter(), time.process_time()
        try:
            markers = run_units(
                ingest_unit,
                todo,
                (str(stage), folders, cfg, process_file, run),
                workers=workers,
                engine=engine,
                address=address,
                desc="ingest",
                unit="file",
                total_items=sum(len(u.items) for u in todo),
                threads=True,  # a unit's work is in its sandbox child; a thread only supervises
                on_abort=pool.stop,  # Ctrl-C or a failed unit: the children in flight die now
                on_result=(lambda u, m: early.add(m)) if early else None,
            )
            process_wall = time.perf_counter() - start
            supervise = time.process_time() - cpu  # this process while the children worked
            early_cpu = early.cpu() if early is not None else 0.0  # rewrites ahead, so far
            start, cpu = time.perf_counter(), time.process_time()
            rows = {m["unit"]: m.pop("rows") for m in markers}
            staged.update((m["unit"], m) for m in markers)
            final = commit_units(
                out, stage, units, dedup, rows, final, staged, cfg, workers, run, early, len(roots)
            )
        except BaseException:  # Ctrl-C or an error: the children at work die now
            _EARLY.pop(run, None)
            pool.stop()
            if early is not None:
                early.close()
            close_pool(pool)
            raise
        _EARLY.pop(run, None)
        if early is not None:
            early.close()
        close_pool(pool, wait=False)  # idle: they exit on their own
        manifest = {
            "kind": "meshes",
            "bptdata_version": __version__,
            "pipeline": cfg.name,
            "config": config,
            "inputs": roots,
            "columns": MESHES_SCHEMA.names,
        }
        manifest = finalize(out, manifest, len(units), final)
        shutil.rmtree(stage, ignore_errors=True)
        timings = merged_counters(out, final)
        timings["wall_process"] = process_wall
        timings["supervise"] = supervise - early_cpu
        timings["wall_commit"] = time.perf_counter() - start
        # dedup, links, manifest (this process), the rewrites (in children, from their markers)
        # and those done ahead (this process: after the units, in the time measured here)
        timings["commit"] = timings.get("commit", 0.0) + time.process_time() - cpu + early_cpu
        manifest["timings"] = timings
        return manifest


def summary_table(manifest: dict) -> str:
    """The closing summary: discovered, kept, and rejected per reason."""
    c = manifest["counts"]
    lines = [f"{'outcome':<28} {'files':>7}", f"{'discovered':<28} {c['discovered']:>7}"]
    lines.append(f"{'kept':<28} {c['kept']:>7}")
    lines.append(f"{'rejected':<28} {c['rejected']:>7}")
    for reason, k in sorted(c["reasons"].items(), key=lambda kv: (-kv[1], kv[0])):
        lines.append(f"  {reason:<26} {k:>7}")
    return "\n".join(lines)
