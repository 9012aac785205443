"""Damaged datasets are named with what to do: shards checked against the manifest's sha256
by the readers, stats and train; truncated manifests and garbage rejects tables; a report
folder that is not bptdata's; references found through samples.json."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
import trimesh

from bptdata.dataset import DatasetError, iter_records, load_manifest, read_rejects
from bptdata.stats.compute import compute_stats
from bptdata.stats.report import write_report
from bptdata.train.eval import evaluate

sys.path.insert(0, str(Path(__file__).parent))
from train_helpers import make_train_dataset, small_meshes, tiny_config  # noqa: E402


def _bptdata(*args, timeout=300):
    return subprocess.run(
        [sys.executable, "-m", "bptdata.cli", *map(str, args)],
        capture_output=True,
        text=True,
        timeout=timeout,
    )


def _one_line(proc) -> str:
    err = proc.stderr.strip()
    assert proc.returncode == 1, proc.stderr
    assert "Traceback" not in err and len(err.splitlines()) == 1, err
    return err


@pytest.fixture
def data(tmp_path):
    return make_train_dataset(tmp_path / "train", small_meshes(), num_points=64, shards=2)


def _flip(path: Path, at: float = 0.5) -> None:
    raw = bytearray(path.read_bytes())
    raw[int(len(raw) * at)] ^= 0xFF
    path.write_bytes(bytes(raw))


def test_a_flipped_byte_is_caught_by_stats_and_train_naming_the_shard(data, tmp_path):
    pytest.importorskip("torch")
    from bptdata.train.loop import train

    shard = data / "data" / "shard-00001.parquet"
    _flip(shard)
    want = r"shard-00001\.parquet: damaged .*re-run the bptdata tokenize command"
    with pytest.raises(DatasetError, match=want):
        compute_stats(data, compare=False)
    with pytest.raises(DatasetError, match=want):
        list(iter_records(data, columns=["uid"]))
    with pytest.raises(DatasetError, match=want):
        train(data, tmp_path / "run", tiny_config(max_steps=1), log=lambda s: None)
    assert not (tmp_path / "run").exists()
    assert "shard-00001.parquet: damaged" in _one_line(_bptdata("stats", data, "--no-compare"))
    err = _one_line(_bptdata("train", data, "--out", tmp_path / "run2", "--max-steps", "1"))
    assert "shard-00001.parquet: damaged" in err


def test_a_truncated_manifest_and_garbage_rejects_are_named(data):
    rejects = data / "rejects" / "rejects.parquet"
    rejects.write_bytes(b"not parquet at all")
    with pytest.raises(DatasetError, match=r"rejects\.parquet: damaged"):
        read_rejects(data)
    with pytest.raises(DatasetError, match=r"rejects\.parquet: damaged"):
        compute_stats(data, compare=False)
    manifest = data / "manifest.json"
    manifest.write_text(manifest.read_text()[:40])
    with pytest.raises(DatasetError, match=r"manifest\.json: damaged"):
        load_manifest(data)
    assert "manifest.json: damaged" in _one_line(_bptdata("stats", data))


def test_stats_report_refuses_a_folder_it_did_not_write(data, tmp_path):
    mine = tmp_path / "site"
    mine.mkdir()
    (mine / "index.html").write_text("<p>my own page</p>")
    err = _one_line(_bptdata("stats", data, "--no-compare", "--report", mine))
    assert f"{mine}: is not empty and is no bptdata report" in err
    assert (mine / "index.html").read_text() == "<p>my own page</p>"
    with pytest.raises(ValueError, match="no bptdata report"):
        write_report(compute_stats(data, compare=False), mine)
    ours = tmp_path / "report"
    stats = compute_stats(data, compare=False)
    write_report(stats, ours)
    (ours / "img" / "extra.png").write_bytes(b"")
    assert write_report(stats, ours).exists()  # its own report it replaces


def test_eval_finds_references_through_samples_json_and_a_tree(tmp_path):
    inputs = tmp_path / "assets" / "deep"
    inputs.mkdir(parents=True)
    box = trimesh.creation.box((1, 2, 3))
    box.export(inputs / "crate.obj")
    trimesh.creation.icosahedron().export(inputs / "ball.ply")
    gen = tmp_path / "samples"
    gen.mkdir()
    box.export(gen / "crate.obj")
    trimesh.creation.icosahedron().export(gen / "ball.obj")
    samples = [
        {
            "input": "elsewhere/crate.obj",
            "input_path": str(inputs / "crate.obj"),
            "output": str(gen / "crate.obj"),
        },
        {
            "input": "ball.ply",
            "input_path": str(inputs / "ball.ply"),
            "output": str(gen / "ball.obj"),
        },
    ]
    (gen / "samples.json").write_text(json.dumps({"samples": samples}))
    res = evaluate(gen, num_points=256)
    assert res["evaluated"] == 2 and res["failed"] == 0
    assert {r["reference"] for r in res["rows"]} == {
        str(inputs / "crate.obj"),
        str(inputs / "ball.ply"),
    }
    (gen / "samples.json").unlink()
    tree = evaluate(gen, tmp_path / "assets", num_points=256)  # found in the tree
    assert tree["evaluated"] == 2
    assert evaluate(gen, num_points=256)["failed"] == 2
