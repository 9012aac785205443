"""``bptdata ingest``: folders of 3D assets to a curated, de-duplicated meshes dataset.

The first stage of the data flow (docs/pipeline.md): discover files (sorted, :mod:`.discover`), then per unit of
``files_per_unit`` entries, in a supervised sandbox child, each file loaded safely, quantized,
measured and filtered (:mod:`.process`); the unit's copies dropped and its shard written
atomically to ``OUT/_stage``; then the units committed in order, later copies of a mesh
rejected as ``duplicate`` (:mod:`.dedup`), a manifest written and ``_stage`` removed; the
lifecycle is :func:`bptdata.run.stage.run_stage`'s. The output is the same for any worker count
or engine, and across a kill and resume.

Example
-------
>>> from bptdata.ingest import ingest
>>> manifest = ingest(["assets/"], "data/meshes", pipeline="default", workers=2)  # doctest: +SKIP
>>> manifest["counts"]["kept"], manifest["counts"]["reasons"]  # doctest: +SKIP
"""

from __future__ import annotations

import importlib
import os
import shutil
import uuid
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from ..dataset.folder import prepare_output
from ..dataset.units import DoneMarker, Unit, UnitResult, done_units, write_unit
from ..dataset.write import arrow_without_pandas
from ..errors import DatasetError, pack_os_error, raise_packed
from ..io.open import inside
from ..record import MeshRecord, Reject
from ..run.child import memory_budget
from ..run.sandbox import close_pool
from ..run.stage import Stage, run_stage
from ..schema import MESHES_SCHEMA, grouped_schema
from .config import Pipeline, load_pipeline
from .dedup import KeptRow, StagedUnit, commit_units, drop_duplicates, reject_order, source_label
from .discover import discover
from .neardup import NearCommit, signature_rows, with_signatures, write_signatures
from .pool import ingest_pool, preload, write_timeout
from .process import StepTimer, process_file, records_table

STAGE_DIR = "_stage"


def ingest_unit(
    unit: Unit,
    stage: str,
    roots: list[str],
    cfg: Pipeline,
    work=process_file,
    run: str = "ingest",
) -> StagedUnit:
    """Process one unit's files and write them to the staging dataset ``stage`` (engine fn).

    The whole unit runs in this thread's sandbox child (:func:`_unit_in_child`): ``work(path,
    cfg, root, timer)`` for each file (:func:`~bptdata.ingest.process.process_file`; ``root``:
    its input folder), then the unit's shard and marker, so that no mesh crosses a pipe. The
    child reports each file before starting it; a crash or hang costs that file (``crashed``,
    ``timeout``): the unit runs again in a fresh child with the file marked, the others giving
    the same results. Returns the done marker, plus the kept rows' ``(uid, label)`` pairs
    (:func:`~bptdata.ingest.dedup.source_label`) for the commit. The child comes from this
    process's sandbox pool ``run``.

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
        pool = ingest_pool(cfg, run, create=False) or ingest_pool(cfg)
        with pool.borrow() as box:
            out, step = box.supervise(_unit_in_child, args, timeout, cfg.load.timeout_s)
        if out.status == "ok":
            raise_packed(out.value)  # a full or read-only disk: its own one line, with errno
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
) -> StagedUnit | dict:
    """The body of :func:`ingest_unit`, in the sandbox child; ``failed`` files are not run.

    Each file gets ``load.max_memory_mb`` beyond what the child holds when the file starts; the
    unit's write, bptdata's own work, runs without that limit. A full disk comes back as
    :func:`~bptdata.errors.pack_os_error`'s value.
    """
    records: list[MeshRecord] = []
    rejects: list[Reject] = []
    timer = StepTimer()
    for e in unit.items:
        if e.reason:
            rejects.append(Reject(e.source, "discover", e.reason, e.detail, root=e.root))
    for k, (root_i, rel, reason, _) in enumerate(unit.items):
        if reason:
            continue
        progress(k)
        if k in failed:
            status, detail = failed[k]
            rejects.append(Reject(rel, "load", status, detail, root=root_i))
            continue
        with timer("sandbox"):  # the child's own cost per file
            memory_budget(cfg.load.max_memory_mb)
        try:
            res = work(os.path.join(roots[root_i], rel), cfg, roots[root_i], timer)
        except MemoryError:  # escaped the per-step handlers
            res = Reject(rel, "load", "out_of_memory", "MemoryError: over the memory limit")
        except Exception as exc:
            res = Reject(rel, "load", "internal_error", f"{type(exc).__name__}: {exc}")
        res.source, res.root = rel, root_i
        (records if isinstance(res, MeshRecord) else rejects).append(res)
    progress(len(unit.items))  # writing
    memory_budget(0)
    arrow_without_pandas()
    grouped = cfg.neardup.mode != "off"
    with timer("write"):
        if cfg.dedup.enabled:  # repeats inside the unit; the commit finds the others
            records = drop_duplicates(records, len(roots), rejects)
        rejects.sort(key=reject_order)
        table = records_table(records, grouped=grouped)
    if grouped:
        with timer("neardup"):
            near = signature_rows(records)
    cpu = {k: float(v) for k, v in sorted(timer.t.items())}
    result = UnitResult(table, rejects, cpu, len(unit.items))
    try:
        if grouped:  # before the marker, which commits the unit
            write_signatures(stage, unit.index, near)
        marker = write_unit(stage, unit.index, result, timer="write")
    except OSError as exc:
        return pack_os_error(exc)
    # for the commit pass, not on disk: the kept rows' uids and sources (as details name
    # them), so that it need not read them back from the shard
    rows = [KeptRow(r.uid, source_label(r.source, r.root, len(roots))) for r in records]
    return StagedUnit(marker, rows)


def _unit_bytes(unit: Unit, roots: list[str]) -> int:
    """Bytes of the files a unit will load (its expected cost)."""
    total = 0
    for e in unit.items:
        if not e.reason:
            root = roots[e.root]
            try:
                total += os.path.getsize(
                    os.path.join(root, e.source) if os.path.isdir(root) else root
                )
            except OSError:
                pass
    return total


def _schedule(todo: list[Unit], roots: list[str], workers: int) -> list[Unit]:
    """The order to run units in (the output does not depend on it).

    Index order with one worker. With several workers, the units over a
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


#: reject reasons a re-run retries: an optional package installed since may read the file
RETRIED = frozenset({"missing_package"})


def retry_missing_packages(
    final: dict[int, DoneMarker], staged: dict[int, DoneMarker]
) -> tuple[dict[int, DoneMarker], dict[int, DoneMarker]]:
    """The done markers to keep: those of units before the first one with a ``RETRIED``
    reject. A mesh read now may be a copy of a later unit's kept row, which an uninterrupted
    run would have rejected as the duplicate, so every final unit from there on is redone
    (staged ones hold no cross-unit decisions and stay, unless they retry themselves)."""
    retry = [i for i, m in {**final, **staged}.items() if RETRIED & set(m.reasons)]
    if not retry:
        return final, staged
    first = min(retry)
    final = {i: m for i, m in final.items() if i < first}
    staged = {i: m for i, m in staged.items() if i not in retry}
    return final, staged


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
        ``shards`` with rows and sha256), plus ``timings`` (not on disk): ``cpu_s`` per step
        summed over the units (:func:`bptdata.run.stage.run_stage`).

    Raises
    ------
    FileNotFoundError
        When a source does not exist.
    bptdata.dataset.DatasetError
        When ``out`` holds a run with another configuration or input.
    """
    cfg = pipeline if isinstance(pipeline, Pipeline) else load_pipeline(pipeline)
    stage = IngestStage(sources, out, cfg, workers)
    return run_stage(stage, out, workers=workers, engine=engine, address=address)


class IngestStage(Stage):
    """The ingest stage for :func:`~bptdata.run.stage.run_stage`: units of discovered entries,
    each run in a sandbox child into the staging folder ``OUT/_stage``, then committed into
    ``OUT`` in order with the cross-unit de-duplication (:func:`.dedup.commit_units`)."""

    name, kind, schema, item = "ingest", "meshes", MESHES_SCHEMA, "file"
    threads = True  # a unit's work is in its sandbox child; a thread only supervises
    unit_fn = staticmethod(ingest_unit)

    def __init__(
        self, sources: list[str | os.PathLike], out: str | os.PathLike, cfg: Pipeline, workers: int
    ):
        self.cfg, self.workers = cfg, workers
        self.inputs = _input_roots(sources, out)
        exclude = (os.path.realpath(out),)
        self.entries, self.seen = discover(
            self.inputs, cfg.discover, cfg.load.max_file_bytes, exclude
        )
        self.config = cfg.to_dict()
        self.schema = grouped_schema(MESHES_SCHEMA, cfg.neardup.mode != "off")
        self.run = f"ingest-{uuid.uuid4().hex}"  # this call's sandbox pool: other runs keep theirs
        self.stage_dir: Path | None = None
        self.final: dict[int, DoneMarker] = {}
        self.staged: dict[int, DoneMarker] = {}

    def units(self) -> list[Unit]:
        n, items = self.cfg.discover.files_per_unit, self.entries
        return [Unit(k // n, items[k : k + n]) for k in range(0, len(items), n)]

    def identity(self) -> dict:
        return {"inputs": self.inputs, "entries": self.seen}

    def prepare(self, out: Path, fingerprint: dict) -> dict[int, DoneMarker]:
        self.stage_dir = prepare_output(out / STAGE_DIR, fingerprint, own=True)
        final, staged = done_units(out), done_units(self.stage_dir)
        if self.cfg.neardup.mode != "off":  # a unit without its signatures runs again
            final, staged = with_signatures(out, final), with_signatures(self.stage_dir, staged)
        self.final, self.staged = retry_missing_packages(final, staged)
        return {**self.final, **self.staged}

    def schedule(self, todo: list[Unit], workers: int) -> list[Unit]:
        return _schedule(todo, self.inputs, workers)

    def unit_args(self, out: Path) -> tuple:
        folders = [r if os.path.isdir(r) else os.path.dirname(r) for r in self.inputs]
        return (str(self.stage_dir), folders, self.cfg, process_file, self.run)

    @contextmanager
    def session(self) -> Iterator:
        for name in preload(self.cfg):  # once here, so every forked worker and child has them
            importlib.import_module(name)
        pool = ingest_pool(self.cfg, self.run)
        try:
            yield pool.stop  # Ctrl-C or a failed unit: the children in flight die now
        except BaseException:
            pool.stop()
            close_pool(pool)
            raise
        close_pool(pool, wait=False)  # idle: they exit on their own

    def commit(self, out: Path, units: list[Unit], done: dict, results: list) -> dict:
        self.staged.update((r.marker.unit, r.marker) for r in results)
        mode = self.cfg.neardup.mode
        return commit_units(
            out,
            self.stage_dir,
            units,
            dedup=self.cfg.dedup.enabled,
            rows={r.marker.unit: r.rows for r in results},
            final=self.final,
            staged=self.staged,
            cfg=self.cfg,
            workers=self.workers,
            run=self.run,
            roots=len(self.inputs),
            near=None if mode == "off" else NearCommit(len(self.inputs), mode == "reject"),
        )

    def finish(self, out: Path) -> None:
        shutil.rmtree(self.stage_dir, ignore_errors=True)


def _input_roots(sources: list[str | os.PathLike], out: str | os.PathLike) -> list[str]:
    """The absolute input roots; refused when one is missing, not UTF-8, or holds ``out``."""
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
        if inside(os.path.realpath(s), out_real):
            raise DatasetError(
                f"--out {out} is an input folder or holds one ({s}): give a folder outside "
                "the inputs (one inside an input folder is fine: it is not read as input)"
            )
    return roots


def summary_table(manifest: dict) -> str:
    """The closing summary: discovered, kept, and rejected per reason."""
    c = manifest["counts"]
    lines = [f"{'outcome':<28} {'files':>7}", f"{'discovered':<28} {c['discovered']:>7}"]
    lines.append(f"{'kept':<28} {c['kept']:>7}")
    lines.append(f"{'rejected':<28} {c['rejected']:>7}")
    for reason, k in sorted(c["reasons"].items(), key=lambda kv: (-kv[1], kv[0])):
        lines.append(f"  {reason:<26} {k:>7}")
    return "\n".join(lines)
