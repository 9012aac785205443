"""Fixtures for the trainer and sampler tests: small training datasets made from trimesh meshes.

The dataset is written the way ``bptdata tokenize`` writes one: reference preprocessing, BPT
encode, surface points of the quantized mesh (:func:`bptdata.points.sample_surface`, seeded by
the uid), rows of ``TRAIN_FIELDS`` written with :func:`bptdata.dataset.units.write_unit` and
:func:`bptdata.dataset.folder.finalize`.
"""

from __future__ import annotations

import hashlib
from pathlib import Path

import numpy as np
import pyarrow as pa
import trimesh

from bptdata.codec import encode
from bptdata.dataset.folder import finalize
from bptdata.dataset.units import UnitResult, write_unit
from bptdata.points import sample_surface, uid_seed
from bptdata.quantize import preprocess
from bptdata.schema import TRAIN_FIELDS, TRIPLE_F16, TRIPLE_I16, TRIPLE_I32, triples_column

TRAIN_SCHEMA = pa.schema(TRAIN_FIELDS)


def one_torch_thread() -> None:
    """Run torch on one thread: on CI's 2 shared cores, two threads contend (3-5x slower)."""
    import torch

    torch.set_num_threads(1)


def small_meshes() -> dict[str, trimesh.Trimesh]:
    """Eight distinct meshes of 4-24 faces, by name."""
    tet = trimesh.Trimesh(
        [[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]], [[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]]
    )
    octa = trimesh.Trimesh(
        [[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1]],
        [[0, 2, 4], [2, 1, 4], [1, 3, 4], [3, 0, 4], [2, 0, 5], [1, 2, 5], [3, 1, 5], [0, 3, 5]],
    )
    return {
        "cube": trimesh.creation.box((1, 1, 1)),
        "slab": trimesh.creation.box((2.0, 1.0, 0.3)),
        "tower": trimesh.creation.box((0.4, 0.5, 2.0)),
        "tet": tet,
        "octa": octa,
        "ico": trimesh.creation.icosahedron(),
        "cone": trimesh.creation.cone(radius=1.0, height=2.0, sections=6),
        "prism": trimesh.creation.cylinder(radius=1.0, height=1.5, sections=5),
    }


def write_meshes(folder: Path, meshes: dict[str, trimesh.Trimesh]) -> list[Path]:
    """Write each mesh as ``<name>.obj``; return the paths in name order."""
    folder.mkdir(parents=True, exist_ok=True)
    paths = []
    for name, mesh in sorted(meshes.items()):
        p = folder / f"{name}.obj"
        mesh.export(p)
        paths.append(p)
    return paths


def train_row(name: str, mesh: trimesh.Trimesh, num_points: int) -> dict:
    """One training row (TRAIN_FIELDS) of a mesh, as ``bptdata tokenize`` makes it."""
    q = preprocess(np.asarray(mesh.vertices), np.asarray(mesh.faces))
    tokens = encode(q.vertices, q.faces)
    uid = hashlib.sha256(q.vertices.tobytes() + q.faces.tobytes()).hexdigest()[:32]
    pts, nrm, _ = sample_surface(q.vertices, q.faces, num_points, uid_seed(uid))
    return {
        "uid": uid,
        "source": f"{name}.obj",
        "tokens": tokens,
        "vertices": q.vertices,
        "faces": q.faces,
        "points": pts,
        "normals": nrm,
    }


def rows_table(rows: list[dict]) -> pa.Table:
    return pa.table(
        {
            "uid": pa.array([r["uid"] for r in rows], pa.string()),
            "source": pa.array([r["source"] for r in rows], pa.string()),
            "root": pa.array([r.get("root", 0) for r in rows], pa.int32()),
            "tokens": pa.array([r["tokens"].astype(np.int16) for r in rows], pa.list_(pa.int16())),
            "num_tokens": pa.array([len(r["tokens"]) for r in rows], pa.int32()),
            "num_faces": pa.array([len(r["faces"]) for r in rows], pa.int32()),
            "num_vertices": pa.array([len(r["vertices"]) for r in rows], pa.int32()),
            "ratio": pa.array(
                [len(r["tokens"]) / (9 * len(r["faces"])) for r in rows], pa.float32()
            ),
            "quality": pa.array([r.get("quality", np.nan) for r in rows], pa.float32()),
            "vertices": triples_column([r["vertices"] for r in rows], TRIPLE_I16),
            "faces": triples_column([r["faces"] for r in rows], TRIPLE_I32),
            "points": triples_column([r["points"] for r in rows], TRIPLE_F16),
            "normals": triples_column([r["normals"] for r in rows], TRIPLE_F16),
        },
        schema=TRAIN_SCHEMA,
    )


def make_train_dataset(
    out: Path,
    meshes: dict[str, trimesh.Trimesh],
    num_points: int = 512,
    shards: int = 1,
    row_group_size: int = 64,
) -> Path:
    """A finished training dataset of ``meshes`` in ``out`` (rows in name order)."""
    rows = [train_row(name, m, num_points) for name, m in sorted(meshes.items())]
    per = -(-len(rows) // shards)
    for i in range(shards):
        part = rows[i * per : (i + 1) * per]
        write_unit(out, i, UnitResult(rows_table(part), discovered=len(part)), row_group_size)
    finalize(out, {"kind": "train", "config": {"test": True}}, shards)
    return out


def tiny_config(**train) -> dict:
    """A very small model and loop for tests (seconds on one CPU core), over the tiny base."""
    cfg = {
        "base": "tiny",
        "model": {
            "n_layer": 2,
            "n_head": 2,
            "n_embd": 64,
            "block_size": 160,
            "num_points": 256,
            "num_latents": 16,
            "enc_dim": 32,
            "enc_heads": 2,
            "enc_layers": 1,
            "fourier_freqs": 4,
        },
        "train": {
            "max_steps": 10,
            "batch_tokens": 2048,
            "max_batch": 16,
            "lr": 3e-3,
            "warmup_steps": 5,
            "weight_decay": 0.0,
            "num_workers": 0,
            "val_fraction": 0.0,
            "log_every": 1000,
            "val_every": 1000,
            "ckpt_every": 1000,
        },
    }
    cfg["train"].update(train)
    return cfg


def write_toml(path: Path, cfg: dict) -> Path:
    """Write a config of :func:`tiny_config`'s shape as the TOML ``bptdata train --config``
    reads; return ``path``."""
    import json

    lines = [f'base = "{cfg["base"]}"']
    for table in ("model", "train"):
        lines.append(f"[{table}]")
        lines += [f"{k} = {json.dumps(v)}" for k, v in cfg[table].items()]
    path.write_text("\n".join(lines) + "\n")
    return path
