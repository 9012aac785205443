"""A re-run of the stage that made a damaged dataset repairs it to the bytes of an uninterrupted
run; a damaged input is named before anything is written; files that needed a missing optional
package are retried once it is installed."""

from __future__ import annotations

from pathlib import Path

import pytest
import trimesh

from bptdata.dataset import DatasetError, read_rejects
from bptdata.ingest.stage import ingest
from bptdata.tokenize import tokenize_dataset

PIPELINE = """
name = "one-file-units"
[discover]
files_per_unit = 1
"""


def dataset_bytes(out: Path) -> dict[str, bytes]:
    files = sorted(out.glob("data/shard-*.parquet")) + [
        out / "rejects" / "rejects.parquet",
        out / "manifest.json",
    ]
    return {p.name: p.read_bytes() for p in files}


def _truncate(path: Path) -> None:
    path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])


@pytest.fixture(scope="module")
def made(tmp_path_factory):
    """Assets (one repeats another, across units), their meshes and training datasets."""
    base = tmp_path_factory.mktemp("repair")
    src = base / "assets"
    src.mkdir()
    box, ball = trimesh.creation.box((1, 2, 3)), trimesh.creation.icosphere(1)
    for name, mesh in [("a", box), ("b", ball), ("c", trimesh.creation.cone(1, 2)), ("d", box)]:
        mesh.export(src / f"{name}.obj")
    pipe = base / "p.toml"
    pipe.write_text(PIPELINE)
    ingest([src], base / "meshes", pipe)
    tokenize_dataset(base / "meshes", base / "train", max_len=0, num_points=64, shard_rows=1)
    return src, pipe, base


def test_a_rerun_of_ingest_repairs_a_truncated_shard(made, tmp_path):
    src, pipe, base = made
    out = tmp_path / "meshes"
    ingest([src], out, pipe)
    assert dataset_bytes(out) == dataset_bytes(base / "meshes")
    _truncate(out / "data" / "shard-00001.parquet")
    with pytest.raises(
        DatasetError, match=r"shard-00001\.parquet: damaged .*re-run the bptdata ingest"
    ):
        tokenize_dataset(out, tmp_path / "train", num_points=64)
    assert not (tmp_path / "train").exists()  # named before anything was written
    ingest([src], out, pipe)
    assert dataset_bytes(out) == dataset_bytes(base / "meshes")


def test_a_rerun_of_tokenize_repairs_a_truncated_shard(made, tmp_path):
    _, _, base = made
    out = tmp_path / "train"
    args = dict(max_len=0, num_points=64, shard_rows=1)
    tokenize_dataset(base / "meshes", out, **args)
    raw = bytearray((out / "data" / "shard-00000.parquet").read_bytes())
    raw[len(raw) // 2] ^= 0xFF  # a flipped byte, as a truncation, makes the unit run again
    (out / "data" / "shard-00000.parquet").write_bytes(bytes(raw))
    _truncate(out / "data" / "shard-00002.parquet")
    tokenize_dataset(base / "meshes", out, **args)
    assert dataset_bytes(out) == dataset_bytes(base / "train")


def test_files_of_a_missing_package_are_retried_once_it_is_installed(tmp_path, monkeypatch):
    pytest.importorskip("collada")
    import trimesh.exchange.load as L

    src = tmp_path / "assets"
    (src / "dae").mkdir(parents=True)
    (src / "obj").mkdir()
    box = trimesh.creation.box((1, 2, 3))
    box.export(src / "dae" / "box.dae")
    box.export(src / "obj" / "box.obj")  # the same mesh, in a later unit
    trimesh.creation.icosphere(1).export(src / "obj" / "zball.obj")
    pipe = tmp_path / "p.toml"
    pipe.write_text(PIPELINE)
    reference = ingest([src], tmp_path / "reference", pipe)
    assert reference["counts"]["reasons"] == {"duplicate": 1}  # box.obj repeats box.dae

    out = tmp_path / "meshes"
    missing = trimesh.exceptions.ExceptionWrapper(ImportError("missing `pip install pycollada`"))
    with monkeypatch.context() as m:  # as trimesh is without pycollada (the children fork)
        m.setitem(L.mesh_loaders, "dae", missing)
        first = ingest([src], out, pipe)
    assert first["counts"]["reasons"] == {"missing_package": 1}
    (rej,) = read_rejects(out).to_pylist()
    assert rej["source"] == "dae/box.dae"
    assert "pip install 'bptdata[collada]', then run the same command again" in rej["detail"]
    again = ingest([src], out, pipe)  # now it reads: box.obj becomes the duplicate
    assert again["counts"]["reasons"] == {"duplicate": 1}
    assert dataset_bytes(out) == dataset_bytes(tmp_path / "reference")
