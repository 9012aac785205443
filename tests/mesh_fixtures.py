"""Test fixtures: small meshes datasets written directly through :mod:`bptdata.dataset`.

``write_meshes_dataset`` makes the folder ``bptdata ingest`` would write (shards with the
:data:`bptdata.schema.MESH_FIELDS` columns plus a metric column, rejects, manifest) from trimesh
primitives run through the reference preprocessing, so later stages can be tested without
depending on ingest. (Not named ``datasets.py``: a test that puts ``tests/`` on ``sys.path``
would then shadow Hugging Face ``datasets``.)
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pyarrow as pa
import trimesh

from bptdata import schema
from bptdata.dataset.folder import finalize
from bptdata.dataset.units import UnitResult, write_unit
from bptdata.quantize import Quantized, preprocess
from bptdata.schema import MESH_FIELDS, TRIPLE_I16, TRIPLE_I32, triples_column

MESH_SCHEMA = pa.schema([*MESH_FIELDS, pa.field("collapsed", pa.int32())])


def mesh_uid(q: Quantized) -> str:
    """The uid ingest gives this quantized mesh."""
    return schema.mesh_uid(q.vertices, q.faces)


def primitive(kind: str, i: int) -> trimesh.Trimesh:
    """A deterministic trimesh primitive of ``kind`` varied by ``i``."""
    if kind == "box":
        return trimesh.creation.box(extents=(1.0, 1.0 + 0.1 * i, 2.0 + 0.3 * (i % 5)))
    if kind == "icosphere":
        return trimesh.creation.icosphere(subdivisions=1 + i % 3)
    if kind == "cylinder":
        return trimesh.creation.cylinder(radius=0.5, height=1.0 + 0.2 * i, sections=8 + i % 24)
    if kind == "capsule":
        return trimesh.creation.capsule(height=1.0 + 0.1 * i, radius=0.4, count=(8 + i % 8, 8))
    if kind == "torus":
        return trimesh.creation.torus(1.0, 0.3 + 0.02 * (i % 5), 16 + i % 8, 8 + i % 4)
    raise ValueError(kind)


KINDS = ("box", "icosphere", "cylinder", "capsule", "torus")


def synthetic_meshes(n: int) -> list[tuple[str, Quantized]]:
    """``n`` (source name, quantized mesh) pairs, all different."""
    out = []
    for i in range(n):
        kind = KINDS[i % len(KINDS)]
        m = primitive(kind, i // len(KINDS))
        # an anisotropic stretch (normalization removes uniform scale) keeps every mesh distinct
        v = m.vertices * np.array([1.0, 1.0 + 0.037 * i, 1.0 + 0.023 * (i % 7)])
        out.append((f"synthetic/{kind}-{i:04d}.ply", preprocess(v, m.faces)))
    uids = [mesh_uid(q) for _, q in out]
    assert len(set(uids)) == len(uids), "synthetic meshes must be distinct"
    return out


def meshes_table(items: list[tuple[str, Quantized]]) -> pa.Table:
    """Rows of a meshes dataset for (source, quantized mesh) pairs."""
    return pa.Table.from_pydict(
        {
            "uid": [mesh_uid(q) for _, q in items],
            "source": [s for s, _ in items],
            "root": pa.array([0] * len(items), pa.int32()),
            "vertices": triples_column([q.vertices for _, q in items], TRIPLE_I16),
            "faces": triples_column([q.faces for _, q in items], TRIPLE_I32),
            "num_vertices": pa.array([len(q.vertices) for _, q in items], pa.int32()),
            "num_faces": pa.array([len(q.faces) for _, q in items], pa.int32()),
            "collapsed": pa.array([q.collapsed for _, q in items], pa.int32()),
        },
        schema=MESH_SCHEMA,
    )


def write_meshes_dataset(
    out: str | Path, items: list[tuple[str, Quantized]], shard_rows: int = 16
) -> Path:
    """Write a finished meshes dataset of ``items`` to ``out`` (shards of ``shard_rows``)."""
    out = Path(out)
    chunks = [items[i : i + shard_rows] for i in range(0, len(items), shard_rows)]
    for index, chunk in enumerate(chunks):
        write_unit(out, index, UnitResult(meshes_table(chunk), [], {}, discovered=len(chunk)))
    finalize(out, {"kind": "meshes", "stage": "ingest", "config": {"fixture": True}}, len(chunks))
    return out


def synthetic_dataset(out: str | Path, n: int, shard_rows: int = 16) -> Path:
    """A meshes dataset of ``n`` synthetic primitives."""
    return write_meshes_dataset(out, synthetic_meshes(n), shard_rows)
