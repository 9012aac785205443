"""One input file to one record: read (checked as opened), load, quantize, measure, filter.

:func:`process_file` runs in a sandbox child (:mod:`bptdata.ingest.stage`) and returns a
:class:`~bptdata.record.MeshRecord` to keep or a :class:`~bptdata.record.Reject` with its
stage, reason, detail and metrics. CPU seconds per step go to a :class:`StepTimer`.
"""

from __future__ import annotations

import hashlib
import os
import time
from collections import Counter
from collections.abc import Iterator
from contextlib import contextmanager

import pyarrow as pa

from ..io.load import LoadError, load_mesh_safe, precheck
from ..io.members import load_member, member_bytes, split_member
from ..io.open import Refused, inside, read_inside
from ..metrics import add_quality, measure
from ..quality_parts import add_part_scores
from ..quantize import preprocess
from ..record import MeshRecord, Reject
from ..schema import (
    MESHES_SCHEMA,
    METRIC_FIELDS,
    SOURCE_FIELDS,
    TRIPLE_I16,
    TRIPLE_I32,
    grouped_schema,
    mesh_uid,
    triples_column,
)
from .config import Pipeline
from .filters import apply_filters
from .overrides import apply_review

#: per-file timing counters (seconds), summed over a unit; ``parse`` is a part of ``load``
STAGES = ("precheck", "load", "parse", "quantize", "metrics", "filter", "hash", "write", "sandbox")


class StepTimer:
    """CPU seconds per named step, summed (CPU, not wall time: figures that mean something on
    a shared machine). ``t`` is a Counter: ``with timer("load"): ...``."""

    def __init__(self):
        self.t: Counter = Counter()

    @contextmanager
    def __call__(self, step: str) -> Iterator[None]:
        start = time.process_time()
        try:
            yield
        finally:
            self.t[step] += time.process_time() - start


def read_input(path: str, root: str | None, max_bytes: int) -> bytes:
    """The bytes of the input file ``path`` as it is now: the discovery's checks again, on the
    file opened (it may have been replaced since it was listed).

    With ``root`` (the input folder; None: not checked) the path is resolved and refused if it
    leads out, then read through :func:`bptdata.io.open.read_inside`; it must be a regular
    file, not empty, at most ``max_bytes``.

    Raises
    ------
    LoadError
        ``not_a_file``, ``unsafe_reference``, ``empty_file``, ``too_large_file`` (each
        "since it was listed") or ``load_error`` (it cannot be opened or read).
    """
    real, real_root = path, None
    if root is not None:  # resolved and checked before it is opened, then opened as resolved
        real, real_root = os.path.realpath(path), os.path.realpath(root)
        if not inside(real, real_root):
            raise LoadError(path, "unsafe_reference", _SINCE["unsafe_reference"])
    try:
        data = read_inside(real, real_root, max_bytes)
    except Refused as exc:
        raise LoadError(path, exc.reason, _SINCE.get(exc.reason, exc.detail + _GROWN)) from None
    except OSError as exc:
        raise LoadError(path, "load_error", f"cannot read: {exc.strerror or exc}") from None
    if not data:
        raise LoadError(path, "empty_file", "zero bytes (emptied since it was listed)")
    return data


#: the details of read_input's refusals
_SINCE = {
    "unsafe_reference": "resolves outside the input root (replaced since it was listed)",
    "not_a_file": "not a regular file (replaced since it was listed)",
}
_GROWN = " (grown since it was listed)"


def process_file(path: str, cfg: Pipeline, root: str | None = None, timer=None):
    """Load, quantize, measure and filter one file; a MeshRecord to keep or a Reject.

    ``root``: the input folder it was found in (:func:`read_input` checks it is still there).
    ``timer`` (:class:`StepTimer`) gets CPU seconds per step: ``load`` is reading the file
    (once: the header checks, the hash and trimesh use the same bytes), trimesh's own parse
    (``parse``, also given apart) and flattening the scene. The record's ``source`` is
    ``path``; the caller sets it relative to its root.
    """
    step = timer or StepTimer()
    inner = split_member(path)  # a mesh file inside an archive (discovery lists them)
    try:
        if inner is not None:
            archive, member = inner
            if root is not None and not inside(os.path.realpath(archive), os.path.realpath(root)):
                raise LoadError(path, "unsafe_reference", _SINCE["unsafe_reference"])
            with step("load"):
                data = member_bytes(archive, member, cfg.load.max_file_bytes)
            with step("hash"):
                file_sha256 = hashlib.sha256(data).hexdigest()
            with step("load"):
                raw, refused = load_member(
                    archive, member, cfg.load.max_faces, step.t, data, cfg.load.max_file_bytes
                )
        else:
            with step("load"):
                data = read_input(path, root, cfg.load.max_file_bytes)
            with step("precheck"):
                precheck(path, cfg.load.max_faces, data)
            with step("hash"):
                file_sha256 = hashlib.sha256(data).hexdigest()
            with step("load"):
                raw, refused = load_mesh_safe(
                    path, cfg.load.max_faces, False, step.t, data, cfg.load.max_file_bytes
                )
    except LoadError as exc:
        return Reject(path, "load", exc.reason, exc.detail)
    except MemoryError:
        return Reject(path, "load", "out_of_memory", "over the memory limit while loading")
    del data
    if refused and cfg.load.unsafe_reference == "reject":
        return Reject(path, "load", "unsafe_reference", "refused: " + "; ".join(refused))
    try:
        with step("quantize"):
            q = preprocess(
                raw.vertices, raw.faces, cfg.quantize.bits, cfg.quantize.drop_duplicate_faces
            )
    except MemoryError:
        return Reject(path, "quantize", "out_of_memory", "over the memory limit while quantizing")
    if len(q.faces) == 0:
        detail = f"all {len(raw.faces)} faces degenerate at {cfg.quantize.bits} bits"
        return Reject(path, "quantize", "quantization_collapse", detail)
    duplicates = len(raw.faces) - q.collapsed - len(q.faces)
    mc = cfg.metrics
    try:
        with step("metrics"):
            m = measure(
                q.vertices,
                q.faces,
                raw.vertices,
                len(raw.faces),
                q.collapsed,
                duplicate_faces=duplicates,
                decimate_fraction=mc.decimate_fraction,
                decimate_min_faces=mc.decimate_min_faces,
                with_topology=mc.topology,
                decimate_max_edge_cv=mc.decimate_max_edge_cv,
                quality=False,
                mesh_nodes=raw.mesh_nodes,
                materials=raw.materials,
            )
    except MemoryError:
        return Reject(path, "metrics", "out_of_memory", "over the memory limit while measuring")
    except Exception as exc:  # a native metric library failing on odd input
        return Reject(path, "metrics", "metrics_error", f"{type(exc).__name__}: {exc}")
    m["refused_references"] = len(refused)
    m["num_vertices"] = len(q.vertices)
    m["num_faces"] = len(q.faces)
    try:
        with step("filter"):  # the quality measures too, where a rule or the kept row needs them
            qc, model = cfg.quantize, cfg.filters.quality_model

            def measure_quality():  # each sizeable part is scored too, from the raw mesh
                add_quality(m, q.vertices, q.faces, model=model)
                add_part_scores(
                    m,
                    raw.vertices,
                    raw.faces,
                    q.vertices,
                    q.faces,
                    qc.bits,
                    qc.drop_duplicate_faces,
                    model=model,
                )

            verdict = apply_filters(m, cfg.filters, measure_quality)
            outcome = apply_review(verdict, file_sha256, m, cfg.review, measure_quality)
    except MemoryError:
        return Reject(path, "metrics", "out_of_memory", "over the memory limit while measuring")
    with step("hash"):
        uid = mesh_uid(q.vertices, q.faces)
    m["file_sha256"] = file_sha256
    if outcome:
        return Reject(path, outcome[0], outcome[1], outcome[2], m)
    return MeshRecord(uid, path, q.vertices, q.faces, m)


def records_table(
    records: list[MeshRecord], meshes: bool = True, grouped: bool = False
) -> pa.Table | None:
    """Kept records as a table of :data:`~bptdata.schema.MESHES_SCHEMA` (None when empty).

    ``meshes=False``: without the ``vertices`` and ``faces`` columns (a duplicate's reject
    keeps only the others). ``grouped``: with the ``group`` column, each row's own uid (the
    commit moves the rows of a near-duplicate group to its representative's).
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
    if grouped:
        cols["group"] = cols["uid"]
    return pa.table(cols, schema=grouped_schema(MESHES_SCHEMA, grouped))
