"""The tokenize stage: a meshes dataset to a training dataset (BPT tokens and surface points).

For each row of a meshes dataset (``bptdata ingest``), in input order: BPT-encode the quantized
mesh (:func:`bptdata.codec.encode`), reject it as ``too_long`` when the sequence exceeds
``max_len``, then sample ``num_points`` area-weighted surface points with their face normals
(:func:`bptdata.points.sample_surface`, seeded from the uid). Kept rows carry the tokens, the
quantized mesh (so a trainer can augment and re-tokenize) and the points; columns in
:data:`bptdata.schema.TRAIN_FIELDS`.

Work is split into units of ``shard_rows`` consecutive input rows (the same units whatever the
worker count); each unit writes one shard through :func:`bptdata.dataset.units.write_unit` and
:func:`bptdata.run.stage.run_stage` runs the lifecycle, so a killed run re-run with the same
arguments resumes and gives byte-identical shards.

Points and normals are stored as float16 (as the authors' release does): 6 bytes a point instead
of 12. float16 keeps 11 significant bits, so a value in ``[-1, 1]`` is rounded by at most
``2**-12`` (2.4e-4, in ``[0.5, 1)``), far inside one 7-bit quantization cell (2 / 128 = 1.6e-2);
a stored unit normal is within about 0.02 degrees of the exact one (measured by
``bench/bench_tokenize.py`` and tested in ``tests/test_points.py``).
"""

from __future__ import annotations

import math
import os
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from ..codec import encode
from ..constants import MAX_TOKENS, NUM_POINTS, QUANT_BITS
from ..dataset import (
    DatasetError,
    load_manifest,
    manifest_sha256,
    mesh_records,
    read_rows,
    verify_dataset,
)
from ..dataset.units import DoneMarker, Unit, UnitResult, write_unit
from ..io.open import inside
from ..points import NoSurface, sample_surface, uid_seed
from ..record import MeshRecord, Reject
from ..run.stage import Stage, run_stage
from ..schema import (
    TRAIN_SCHEMA,
    TRIPLE_F16,
    TRIPLE_I16,
    TRIPLE_I32,
    grouped_schema,
    triples_column,
)

STAGE = "tokenize"
#: input rows per unit, hence at most this many rows per training shard. With 50k float16
#: points a row is about 0.6 MB, so a shard is at most about 75 MB.
SHARD_ROWS = 128
#: rows per Parquet row group of a training shard: reading one mesh at random decodes at most
#: this many rows (about 5 MB with 50k points)
TRAIN_ROW_GROUP_ROWS = 8
_INPUT_COLUMNS = ["uid", "source", "root", "quality", "group", "vertices", "faces"]
#: input columns a meshes dataset may lack (an older bptdata's; ``group``: a run that did not
#: look for near-duplicates)
_OPTIONAL_COLUMNS = ("root", "quality", "group")


@dataclass(frozen=True)
class TokenizeConfig:
    """Everything that decides the training dataset's bytes (recorded in its manifest).

    Attributes
    ----------
    max_len : int
        Longest token sequence kept; longer ones are rejected ``too_long``. 0 keeps all.
    num_points : int
        Surface points (and normals) stored per mesh.
    shard_rows : int
        Input rows per unit; each unit writes one shard of at most this many rows.
    row_group_rows : int
        Rows per Parquet row group of a shard (small, for random access).
    seed : int
        Mixed with each uid into the seed of its points (:func:`bptdata.points.uid_seed`).
    bits : int
        Quantization bits of the meshes dataset (7 in the reference).
    """

    max_len: int = MAX_TOKENS
    num_points: int = NUM_POINTS
    shard_rows: int = SHARD_ROWS
    row_group_rows: int = TRAIN_ROW_GROUP_ROWS
    seed: int = 0
    bits: int = QUANT_BITS


class TokenizeError(ValueError):
    """Bad arguments or an unreadable meshes dataset; the message says which and why."""


# ---------------------------------------------------------------------------- one mesh


def tokenize_mesh(rec: MeshRecord, config: TokenizeConfig) -> MeshRecord | Reject:
    """Tokens and points of one quantized mesh, or the reason it is rejected.

    Parameters
    ----------
    rec : MeshRecord
        A row of the meshes dataset: ``vertices`` (V, 3) int16 in ``[0, 2**bits)``, ``faces``
        (F, 3) int32 in the reference order; its ``uid`` seeds the points.
    config : TokenizeConfig

    Returns
    -------
    ``rec`` with ``tokens`` (T,) int16, ``points`` (N, 3) and ``normals`` (N, 3) float16 filled;
    or a :class:`~bptdata.record.Reject` of stage ``tokenize`` whose metrics name the uid.
    Reasons: ``empty_mesh``, ``bad_mesh`` (indices or coordinates out of range),
    ``encode_error``, ``too_long``, ``no_surface`` (every face has zero area).
    """
    vertices, faces = rec.vertices, rec.faces
    nv, nf = len(vertices), len(faces)
    metrics = {"uid": rec.uid, "num_vertices": nv, "num_faces": nf}

    def reject(reason: str, detail: str) -> Reject:
        return Reject(rec.source, STAGE, reason, f"{rec.source}: {detail}", metrics, rec.root)

    if nf == 0 or nv == 0:
        return reject("empty_mesh", f"{nv} vertices, {nf} faces")
    res = 1 << config.bits
    if faces.min() < 0 or faces.max() >= nv:
        return reject(
            "bad_mesh", f"face index out of range [0, {nv}): min {faces.min()}, max {faces.max()}"
        )
    if vertices.min() < 0 or vertices.max() >= res:
        detail = f"coordinate out of range [0, {res}): min {vertices.min()}, max {vertices.max()}"
        return reject("bad_mesh", detail)
    try:
        tokens = encode(vertices, faces)
    except Exception as exc:  # one bad mesh never stops the run
        return reject("encode_error", f"{type(exc).__name__}: {exc}")
    metrics["num_tokens"] = len(tokens)
    if config.max_len and len(tokens) > config.max_len:
        return reject("too_long", f"{len(tokens)} tokens > max_len {config.max_len}")
    try:
        points, normals, _ = sample_surface(
            vertices, faces, config.num_points, uid_seed(rec.uid, config.seed), config.bits
        )
    except NoSurface as exc:
        return reject("no_surface", str(exc))
    # stored as float16 (module docstring); converted now so a unit holds half the bytes
    rec.tokens = tokens.astype(np.int16)
    rec.points = points.astype(np.float16)
    rec.normals = normals.astype(np.float16)
    return rec


# ---------------------------------------------------------------------------- one unit


@dataclass(frozen=True)
class InputShard:
    """One shard of the meshes dataset: its path and its row count."""

    path: str
    rows: int


def _unit_slices(shards: Sequence[InputShard], start: int, stop: int):
    """(shard path, local start, local stop) pieces covering global rows [start, stop)."""
    pos = 0
    for s in shards:
        lo, hi = max(start, pos), min(stop, pos + s.rows)
        if lo < hi:
            yield s.path, lo - pos, hi - pos
        pos += s.rows


def _train_table(rows: list[MeshRecord], grouped: bool = False) -> pa.Table:
    tok = [r.tokens for r in rows]
    offsets = np.zeros(len(tok) + 1, dtype=np.int32)
    np.cumsum([len(t) for t in tok], out=offsets[1:])
    flat = np.concatenate(tok) if tok else np.zeros(0, np.int16)
    tokens = pa.ListArray.from_arrays(pa.array(offsets), pa.array(flat, type=pa.int16()))
    num_tokens = np.array([len(t) for t in tok], dtype=np.int32)
    num_faces = np.array([len(r.faces) for r in rows], dtype=np.int32)
    cols = {
        "uid": pa.array([r.uid for r in rows], pa.string()),
        "source": pa.array([r.source for r in rows], pa.string()),
        "root": pa.array([r.root for r in rows], pa.int32()),
        "tokens": tokens,
        "num_tokens": pa.array(num_tokens),
        "num_faces": pa.array(num_faces),
        "num_vertices": pa.array(np.array([len(r.vertices) for r in rows], np.int32)),
        "ratio": pa.array((num_tokens / np.maximum(9 * num_faces, 1)).astype(np.float32)),
        "quality": pa.array([r.metrics.get("quality", math.nan) for r in rows], pa.float32()),
        "vertices": triples_column([r.vertices for r in rows], TRIPLE_I16),
        "faces": triples_column([r.faces for r in rows], TRIPLE_I32),
        "points": triples_column([r.points for r in rows], TRIPLE_F16),
        "normals": triples_column([r.normals for r in rows], TRIPLE_F16),
    }
    if grouped:
        cols["group"] = pa.array([r.metrics["group"] for r in rows], pa.string())
    return pa.Table.from_pydict(cols, schema=grouped_schema(TRAIN_SCHEMA, grouped))


def tokenize_unit(
    unit: Unit,
    shards: Sequence[InputShard],
    out: str,
    config: TokenizeConfig,
    grouped: bool = False,
) -> DoneMarker:
    """Tokenize one unit (global input rows ``unit.items``) and write it; return its marker.

    Top-level and picklable: the local pool and the Ray engine both call it. Every input row
    ends as a kept row or a reject (stage ``tokenize``) whose metrics name its uid. The marker's
    ``cpu_s``: ``read``, ``encode_sample`` and ``write`` (CPU seconds, as ingest's steps).
    ``grouped``: the meshes dataset has a ``group`` column, which the rows keep.
    """
    start, stop = unit.items[0], unit.items[-1] + 1
    kept: list[MeshRecord] = []
    rejects: list[Reject] = []
    cpu = {"read": 0.0, "encode_sample": 0.0}
    for path, lo, hi in _unit_slices(shards, start, stop):
        t = time.process_time()
        try:
            # a meshes dataset written before the root (quality) column existed: all from one root
            # (quality NaN)
            names = pq.read_schema(path).names
            columns = [c for c in _INPUT_COLUMNS if c in names or c not in _OPTIONAL_COLUMNS]
            table = read_rows(path, lo, hi, columns)
        except (OSError, pa.ArrowException) as exc:  # the input itself is damaged: stop, say where
            raise DatasetError(
                f"{path}: cannot read rows {lo}..{hi - 1} ({exc}); re-run bptdata ingest"
            ) from exc
        records = mesh_records(table)
        cpu["read"] += time.process_time() - t
        t = time.process_time()
        for rec in records:
            try:
                out_rec = tokenize_mesh(rec, config)
            except Exception as exc:  # anything unforeseen is this mesh's reject, not a crash
                detail = f"{rec.source}: {type(exc).__name__}: {exc}"
                out_rec = Reject(
                    rec.source, STAGE, "tokenize_error", detail, {"uid": rec.uid}, rec.root
                )
            if isinstance(out_rec, Reject):
                rejects.append(out_rec)
            else:
                kept.append(out_rec)
        cpu["encode_sample"] += time.process_time() - t
    t = time.process_time()
    table = _train_table(kept, grouped) if kept else None
    cpu["write"] = time.process_time() - t
    result = UnitResult(table, rejects, cpu, discovered=stop - start)
    # no dictionary pages: every column but the small counts holds unique values, and without
    # them a shard writes faster and smaller (measured by bench/bench_tokenize.py)
    return write_unit(
        out,
        unit.index,
        result,
        row_group_size=config.row_group_rows,
        use_dictionary=False,
        timer="write",
    )


# ---------------------------------------------------------------------------- the stage


def plan_units(total_rows: int, shard_rows: int) -> list[Unit]:
    """Units of ``shard_rows`` consecutive global input rows (the last may be shorter)."""
    return [
        Unit(i, list(range(s, min(s + shard_rows, total_rows))))
        for i, s in enumerate(range(0, total_rows, shard_rows))
    ]


def tokenize_dataset(
    meshes_dir: str | os.PathLike,
    out: str | os.PathLike,
    max_len: int = MAX_TOKENS,
    num_points: int = NUM_POINTS,
    workers: int = 1,
    engine: str = "local",
    address: str | None = None,
    shard_rows: int = SHARD_ROWS,
    row_group_rows: int = TRAIN_ROW_GROUP_ROWS,
    seed: int = 0,
) -> dict:
    """Turn a meshes dataset into a training dataset; resume a killed run of the same arguments.

    Parameters
    ----------
    meshes_dir : path-like
        A finished meshes dataset (``bptdata ingest --out``).
    out : path-like
        The training dataset folder to write (or resume).
    max_len : int
        Longest token sequence kept (paper: 9600); longer ones are rejected ``too_long`` with
        their length in the detail. 0 disables the limit.
    num_points : int
        Surface points with normals stored per mesh (paper: 50000).
    workers : int
        Processes (local engine) or concurrent tasks (Ray); the output does not depend on it.
    engine : {"local", "ray"}
        Where units run (:func:`bptdata.run.engine.run_units`).
    address : str, optional
        Ray cluster address (``engine="ray"`` only).
    shard_rows : int
        Input rows per unit, hence the most rows in a training shard.
    row_group_rows : int
        Rows per Parquet row group of a training shard.
    seed : int
        Mixed into every mesh's point seed (0 by default).

    Returns
    -------
    dict
        The manifest written to ``out/manifest.json`` (counts, shards with sha256, the resolved
        configuration, the source dataset's manifest sha256), plus ``"timings"`` (seconds,
        summed over units; not in the file).

    Raises
    ------
    TokenizeError
        On bad arguments.
    bptdata.dataset.DatasetError
        When ``meshes_dir`` is not a finished dataset, or ``out`` holds another run.
    """
    if max_len < 0:
        raise TokenizeError(f"max_len must be >= 0 (0 disables the limit), got {max_len}")
    if num_points < 1:
        raise TokenizeError(f"num_points must be >= 1, got {num_points}")
    if shard_rows < 1 or row_group_rows < 1:
        raise TokenizeError("shard_rows and row_group_rows must be >= 1")
    config = TokenizeConfig(max_len, num_points, shard_rows, row_group_rows, seed)
    stage = TokenizeStage(Path(meshes_dir), out, config)
    return run_stage(stage, out, workers=workers, engine=engine, address=address)


class TokenizeStage(Stage):
    """The tokenize stage for :func:`~bptdata.run.stage.run_stage`: units of ``shard_rows``
    input rows, each run by :func:`tokenize_unit`."""

    name, kind, schema, item = STAGE, "train", TRAIN_SCHEMA, "mesh"
    unit_fn = staticmethod(tokenize_unit)

    def __init__(self, meshes_dir: Path, out: str | os.PathLike, config: TokenizeConfig):
        if inside(os.path.realpath(meshes_dir), os.path.realpath(out)):
            raise TokenizeError(
                f"--out {out} is the meshes dataset or holds it ({meshes_dir}): give another "
                "folder (one inside the meshes dataset is fine)"
            )
        src = verify_dataset(meshes_dir)  # a damaged input named now, with "re-run ingest"
        if src.get("kind") == "train":
            raise TokenizeError(
                f"{meshes_dir}: a training dataset (tokenized already), not a meshes dataset; "
                "tokenize takes what bptdata ingest writes; train on this one: bptdata train "
                f"{meshes_dir} --out RUN"
            )
        self.sha = manifest_sha256(meshes_dir)
        self.shards = [
            InputShard(str(meshes_dir / s["path"]), int(s["rows"])) for s in src["shards"]
        ]
        self.total = sum(s.rows for s in self.shards)
        # the near-duplicate groups travel with the rows, where the meshes dataset has them
        self.grouped = bool(self.shards) and "group" in pq.read_schema(self.shards[0].path).names
        self.schema = grouped_schema(TRAIN_SCHEMA, self.grouped)
        self.tcfg = config
        self.config = asdict(config)
        self.inputs = {
            "meshes_dir": str(meshes_dir.resolve()),
            "meshes_manifest_sha256": self.sha,
            "rows": self.total,
        }
        self.licences = list(load_manifest(meshes_dir).get("licences", []))

    def units(self) -> list[Unit]:
        return plan_units(self.total, self.tcfg.shard_rows)

    def identity(self) -> dict:
        return {"meshes_manifest_sha256": self.sha}  # not its path: the dataset may move

    def unit_args(self, out: Path) -> tuple:
        return (self.shards, str(out), self.tcfg, self.grouped)

    def head(self) -> dict:
        return {"licences": self.licences}


def summary(manifest: dict) -> str:
    """A closing summary of a tokenize run: kept, rejected per reason, shards, timings."""
    c = manifest["counts"]
    lines = [
        f"tokenize: {c['discovered']} meshes -> {c['kept']} kept, {c['rejected']} rejected; "
        f"{len(manifest['shards'])} shard(s)"
    ]
    for reason, n in c["reasons"].items():
        lines.append(f"  rejected {reason}: {n}")
    t = (manifest.get("timings") or {}).get("cpu_s") or {}
    if t:
        lines.append(
            "  CPU seconds (summed over units): "
            + ", ".join(f"{k} {v:.1f}" for k, v in sorted(t.items()))
        )
    return "\n".join(lines)
