"""What a path given to a command is, so that a wrong kind of input is named as what it is.

``sample shard-00000.parquet`` or ``train --init chair.glb`` used to fail deep inside a loader
("not a torch checkpoint", "a release file"); :func:`what_is` tells a run folder, a dataset, a
shard, a mesh, a point cloud and a checkpoint file apart by their names and first bytes, and
the ``expect_*`` checks refuse the wrong one with the command that takes it. Nothing here
imports torch.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

from ..dataset import DatasetError, load_manifest
from ..ingest.config import MESH_EXTENSIONS

#: files that mark a folder as a training run (as guard.RUN_MARKERS)
_RUN_FILES = ("meta_*.json", "model_*.pt")
_CLOUDS = (".npy", ".npz", ".xyz", ".pts", ".pcd")
_CHECKPOINTS = (".pt", ".pth", ".ckpt", ".bin")


def _manifest_kind(folder: Path) -> str | None:
    """The ``kind`` of a dataset folder's manifest (``meshes``, ``train``), else None."""
    try:
        return str(load_manifest(folder).get("kind", "unknown"))
    except (DatasetError, OSError, ValueError):
        return None


def what_is(path: str | os.PathLike) -> str:
    """A few words naming what ``path`` is: ``"a run folder"``, ``"a training dataset"``,
    ``"a meshes dataset"``, ``"a Parquet shard"``, ``"a mesh file (.glb)"``, ``"a point
    cloud (.xyz)"``, ``"a checkpoint file"``, ``"a folder"``, ``"a file"`` or ``"missing"``."""
    p = Path(path)
    if p.is_dir():
        if any(next(p.glob(pattern), None) for pattern in _RUN_FILES):
            return "a run folder"
        kind = _manifest_kind(p)
        if kind is not None:
            return "a training dataset" if kind == "train" else f"a {kind} dataset"
        try:
            if json.loads((p / "samples.json").read_text()).get("samples") is not None:
                return "a folder of samples"
        except (OSError, ValueError, AttributeError):
            pass
        return "a folder"
    if not p.exists():
        return "missing"
    name = p.name.lower()
    if name.endswith(".parquet"):
        return "a Parquet shard"
    if name.endswith(_CLOUDS):
        return f"a point cloud ({p.suffix.lower()})"
    if name.endswith(_CHECKPOINTS):
        return "a checkpoint file"
    if any(name.endswith("." + ext) for ext in MESH_EXTENSIONS):
        return f"a mesh file ({p.suffix.lower()})"
    return "a file"


def expect_model(path: str | os.PathLike, command: str) -> None:
    """Refuse a ``path`` that is no run folder or checkpoint file, naming what it is and the
    command that takes it (``command``: how the refused use is spelled, e.g. ``sample``)."""
    kind = what_is(path)
    if kind in ("a run folder", "a checkpoint file", "a file", "missing"):
        return  # the loader names what is wrong with those
    takes = {
        "a training dataset": f"train on it: bptdata train {path} --out RUN",
        "a meshes dataset": f"tokenize it: bptdata tokenize {path} --out TRAIN_DIR",
        "a Parquet shard": f"it is part of the dataset {Path(path).parent}",
        "a folder of samples": f"evaluate it: bptdata eval {path}",
    }.get(kind)
    if takes is None and kind.startswith(("a mesh file", "a point cloud")):
        takes = f"sample it: bptdata sample RUN --input {path} --out DIR"
    takes = takes or "give a run folder"
    raise ValueError(
        f"{path}: {kind}, not a model; {command} takes a run folder (bptdata train --out) or a "
        f"checkpoint file (.pt); {takes}"
    )


def expect_training_data(path: str | os.PathLike) -> None:
    """Refuse a run folder, shard or mesh given to ``train`` as its data, naming it."""
    kind = what_is(path)
    if kind == "a run folder":
        raise ValueError(
            f"{path}: a run folder, not a training dataset; continue it with "
            f"bptdata train DATA --out {path} --resume"
        )
    if kind == "a Parquet shard" or kind.startswith(("a mesh file", "a point cloud")):
        raise ValueError(f"{path}: {kind}, not a training dataset (bptdata tokenize writes one)")
