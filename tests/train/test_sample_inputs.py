"""Sampling as a researcher does it: per-input seeds, any point cloud format, checked options,
stop reasons, and an output folder never mixed with other files."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from click.testing import CliRunner  # noqa: E402

from bptdata.cli import main  # noqa: E402
from bptdata.train.decoding import generate  # noqa: E402
from bptdata.train.inputs import InputError, input_points, read_input  # noqa: E402
from bptdata.train.loop import train  # noqa: E402
from bptdata.train.model import EOS, ModelConfig  # noqa: E402
from bptdata.train.sampler import sample  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # train_helpers
from train_helpers import (  # noqa: E402
    make_train_dataset,
    one_torch_thread,
    small_meshes,
    tiny_config,
    write_meshes,
)

one_torch_thread()
QUIET = {"log": lambda s: None}


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    """A tiny model after two steps: it draws varied streams at temperature 1."""
    root = tmp_path_factory.mktemp("sample-run")
    make_train_dataset(root / "data", small_meshes(), num_points=300)
    train(root / "data", root / "run", tiny_config(max_steps=2), **QUIET)
    return root / "run"


@pytest.fixture(scope="module")
def meshes(tmp_path_factory):
    out = tmp_path_factory.mktemp("inputs")
    paths = write_meshes(out, small_meshes())
    assert len(paths) >= 8
    return paths[:8]


def _draw(run, inputs, out, batch_size=8, **kw) -> dict[str, bytes]:
    rows = sample(
        run, inputs, out, temperature=1.0, max_tokens=60, batch_size=batch_size, **QUIET, **kw
    )
    assert all(r["error"] is None for r in rows), rows
    return {Path(r["input"]).name: Path(r["output"]).read_bytes() for r in rows}


def test_a_sample_depends_on_nothing_else_in_the_command(run, meshes, tmp_path):
    x = meshes[3]
    alone = _draw(run, [x], tmp_path / "alone")[x.name]
    before = _draw(run, [meshes[0], meshes[1], x], tmp_path / "before")[x.name]
    after = _draw(run, [x, meshes[5], meshes[6]], tmp_path / "after")[x.name]
    eight = _draw(run, list(reversed(meshes)), tmp_path / "eight", batch_size=8)
    ones = _draw(run, meshes, tmp_path / "ones", batch_size=1)
    assert alone == before == after == eight[x.name] == ones[x.name]
    assert eight == ones  # every input, batches of 8 and of 1
    assert len(set(eight.values())) > 1  # the inputs do draw different samples
    other_seed = _draw(run, [x], tmp_path / "seed1", seed=1)[x.name]
    assert other_seed != alone


def _cloud(n=1500, seed=0):
    rng = np.random.default_rng(seed)
    p = rng.normal(size=(n, 3))
    p /= np.linalg.norm(p, axis=1, keepdims=True)
    xyz = (p * [1.0, 0.6, 0.4] + [3.0, -1.0, 0.5]).astype(np.float32)
    return xyz, p.astype(np.float32)  # normals of the sphere before the stretch: unit vectors


def _write_ply(path, xyz, normals=None):
    cols = [xyz] if normals is None else [xyz, normals]
    names = ["x", "y", "z"] + ([] if normals is None else ["nx", "ny", "nz"])
    head = ["ply", "format binary_little_endian 1.0", f"element vertex {len(xyz)}"]
    head += [f"property float {n}" for n in names] + ["end_header"]
    body = np.concatenate(cols, axis=1).astype("<f4").tobytes()
    path.write_bytes(("\n".join(head) + "\n").encode() + body)


def _write_pcd(path, xyz, normals, binary):
    fields = "x y z normal_x normal_y normal_z"
    head = [
        "# .PCD v0.7",
        "VERSION 0.7",
        f"FIELDS {fields}",
        "SIZE 4 4 4 4 4 4",
        "TYPE F F F F F F",
        "COUNT 1 1 1 1 1 1",
        f"WIDTH {len(xyz)}",
        "HEIGHT 1",
        "VIEWPOINT 0 0 0 1 0 0 0",
        f"POINTS {len(xyz)}",
        f"DATA {'binary' if binary else 'ascii'}",
    ]
    arr = np.concatenate([xyz, normals], axis=1).astype("<f4")
    if binary:
        body = arr.tobytes()
    else:
        body = "".join(" ".join(f"{v:.9g}" for v in row) + "\n" for row in arr).encode()
    path.write_bytes(("\n".join(head) + "\n").encode() + body)


def test_point_cloud_formats_sample_like_the_same_npy(run, tmp_path):
    xyz, nrm = _cloud()
    with_n = np.concatenate([xyz, nrm], axis=1)
    np.save(tmp_path / "ref.npy", with_n)
    np.save(tmp_path / "bare.npy", xyz)
    _write_ply(tmp_path / "p.ply", xyz, nrm)
    _write_ply(tmp_path / "bare.ply", xyz)
    np.savetxt(tmp_path / "x.xyz", with_n, fmt="%.9g")
    np.savetxt(tmp_path / "bare.xyz", xyz, fmt="%.9g")
    (tmp_path / "count.pts").write_text(
        f"{len(xyz)}\n" + "".join(f"{a:.9g} {b:.9g} {c:.9g} 17 200 10 10\n" for a, b, c in xyz)
    )
    np.savez(tmp_path / "z.npz", points=xyz, normals=nrm)
    np.savez(tmp_path / "one.npz", cloud=xyz)
    _write_pcd(tmp_path / "a.pcd", xyz, nrm, binary=False)
    _write_pcd(tmp_path / "b.pcd", xyz, nrm, binary=True)
    ref = input_points(tmp_path / "ref.npy", 256, seed=4)
    bare = input_points(tmp_path / "bare.npy", 256, seed=4)
    for name in ("p.ply", "x.xyz", "z.npz", "a.pcd", "b.pcd"):
        assert read_input(tmp_path / name).normals_from == "file", name
        assert np.allclose(input_points(tmp_path / name, 256, seed=4), ref, atol=1e-6), name
    for name in ("bare.ply", "bare.xyz", "count.pts", "one.npz"):
        assert read_input(tmp_path / name).normals is None, name
        assert np.allclose(input_points(tmp_path / name, 256, seed=4), bare, atol=1e-5), name
    # estimated normals face outward: away from the centre of this convex cloud
    assert (np.einsum("ni,ni->n", bare[:, :3], bare[:, 3:]) > 0).mean() > 0.95
    names = ["ref.npy", "p.ply", "x.xyz", "z.npz", "a.pcd", "b.pcd"]
    said = []
    rows = sample(
        run,
        [tmp_path / n for n in names],
        tmp_path / "out",
        temperature=1.0,
        max_tokens=60,
        log=said.append,
    )
    assert [r["error"] for r in rows] == [None] * len(names)
    got = [Path(r["output"]).read_bytes() for r in rows]
    assert all(g == got[0] for g in got), [r["tokens"] for r in rows]
    rows = sample(run, [tmp_path / "bare.ply"], tmp_path / "out2", max_tokens=30, log=said.append)
    assert rows[0]["normals"] == "estimated"
    assert any("normals estimated" in s for s in said)


@pytest.mark.parametrize(
    "arr, match",
    [
        (np.zeros((10, 4)), r"\(N, 3\) array of points or \(N, 6\).*got float64 \(10, 4\)"),
        (np.zeros((3, 3)), "at least 4 points"),
        (np.full((10, 3), np.nan), "non-finite"),
        (np.zeros(30), r"got float64 \(30,\)"),
    ],
)
def test_a_cloud_of_the_wrong_shape_is_named(tmp_path, arr, match):
    np.save(tmp_path / "bad.npy", arr)
    with pytest.raises(InputError, match=match) as exc:
        input_points(tmp_path / "bad.npy", 16)
    assert "bad.npy" in str(exc.value)
    (tmp_path / "bad.xyz").write_text("1 2\n3 4\n")
    with pytest.raises(InputError, match="bad.xyz: a point cloud needs x y z"):
        read_input(tmp_path / "bad.xyz")


@pytest.mark.parametrize(
    "flag, value",
    [
        ("--temperature", "-1"),
        ("--temperature", "nan"),
        ("--top-p", "0"),
        ("--top-p", "1.5"),
        ("--top-p", "nan"),
        ("--top-k", "-3"),
        ("--seed", "-1"),
        ("--max-tokens", "2"),
        ("--batch-size", "0"),
    ],
)
def test_each_sampling_flag_is_range_checked(run, meshes, tmp_path, flag, value):
    args = ["sample", str(run), "--input", str(meshes[0]), "--out", str(tmp_path / "o")]
    r = CliRunner().invoke(main, [*args, flag, value])
    assert r.exit_code == 2 and flag in r.output, r.output
    assert not (tmp_path / "o").exists()


@pytest.mark.parametrize(
    "kw, match",
    [
        ({"temperature": -1.0}, "--temperature must be"),
        ({"temperature": float("nan")}, "--temperature must be"),
        ({"top_p": 0.0}, "--top-p must be > 0"),
        ({"top_p": 1.5}, "--top-p must be"),
        ({"top_k": -3}, "--top-k must be"),
        ({"seed": -1}, "--seed must be"),
        ({"max_tokens": 2}, "--max-tokens must be"),
        ({"batch_size": 0}, "--batch-size must be"),
    ],
)
def test_the_python_function_checks_the_same(meshes, tmp_path, kw, match):
    # refused before the run is even read: a missing run folder is not reached
    with pytest.raises(ValueError, match=match):
        sample(tmp_path / "no-run", [meshes[0]], tmp_path / "o", **kw, **QUIET)


class _Logits:
    """A model whose every step gives the same random logits, EOS pushed by ``eos``."""

    max_codes = 120

    def __init__(self, eos: float):
        self.eos = eos

    def encode_points(self, points):
        return torch.zeros(points.shape[0], 1, 1)

    def new_cache(self, batch, max_len=None, dtype=None):
        return None

    def step(self, idx, cond, cache):
        logits = torch.randn(
            idx.shape[0], ModelConfig().vocab_out, generator=torch.Generator().manual_seed(0)
        )
        logits[:, EOS] += self.eos
        return logits


def test_stop_reasons():
    pts = torch.zeros(3, 8, 6)
    assert generate(_Logits(50.0), pts, temperature=1.0).stops == ["eos"] * 3
    assert generate(_Logits(-1e4), pts, temperature=1.0).stops == ["context"] * 3
    assert generate(_Logits(-1e4), pts, 40, temperature=1.0).stops == ["max_tokens"] * 3
    free = generate(_Logits(-1e4), pts, 40, temperature=1.0, grammar=False)
    assert free.stops == ["max_tokens"] * 3 and all(len(s) == 40 for s in free)


def test_samples_json_records_stops_and_the_folder_is_guarded(run, meshes, tmp_path):
    out = tmp_path / "out"
    sample(run, meshes[:2], out, max_tokens=12, **QUIET)
    summary = json.loads((out / "samples.json").read_text())
    assert summary["kind"] == "bptdata samples"
    assert [s["stop"] for s in summary["samples"]] == ["max_tokens", "max_tokens"]
    said = []
    sample(run, meshes[:1], out, max_tokens=12, log=said.append)  # its own folder: allowed
    assert any(f"replacing 1 earlier sample(s) in {out}: {meshes[0].stem}.obj" in s for s in said)
    other = tmp_path / "mine"
    other.mkdir()
    (other / "notes.txt").write_text("mine")
    with pytest.raises(ValueError, match="did not write .*notes.txt.*new or empty --out"):
        sample(run, meshes[:1], other, **QUIET)
    assert sorted(p.name for p in other.iterdir()) == ["notes.txt"]


def test_wrong_kinds_are_named(run, meshes, tmp_path):
    data = run.parent / "data"
    shard = next(data.rglob("*.parquet"))
    cases = [
        (
            ["sample", str(shard), "--input", str(meshes[0]), "--out", str(tmp_path / "a")],
            "a Parquet shard, not a model",
        ),
        (
            ["sample", str(meshes[0]), "--input", str(meshes[0]), "--out", str(tmp_path / "b")],
            "a mesh file (.obj), not a model; sample takes a run folder",
        ),
        (
            ["sample", str(data), "--input", str(meshes[0]), "--out", str(tmp_path / "c")],
            f"a training dataset, not a model; .*bptdata train {data}",
        ),
        (
            ["train", str(data), "--out", str(tmp_path / "d"), "--init", str(meshes[0])],
            "a mesh file (.obj), not a model; --init takes",
        ),
        (
            ["train", str(run), "--out", str(tmp_path / "e")],
            "a run folder, not a training dataset; continue it",
        ),
        (
            ["export", str(shard), "--format", "release", "--out", str(tmp_path / "f.pt")],
            "a Parquet shard, not a model; export takes",
        ),
    ]
    for args, match in cases:
        r = CliRunner().invoke(main, args)
        assert r.exit_code == 1, (args, r.output)
        import re

        assert re.search(match.replace("(", r"\(").replace(")", r"\)"), r.output), r.output
        assert "Traceback" not in r.output and "pickle" not in r.output


def test_what_a_path_is(run, meshes, tmp_path):
    from bptdata.tokenize import TokenizeError, tokenize_dataset
    from bptdata.train.kinds import what_is

    data = run.parent / "data"
    assert what_is(run) == "a run folder" and what_is(data) == "a training dataset"
    assert what_is(next(data.rglob("*.parquet"))) == "a Parquet shard"
    assert what_is(meshes[0]) == "a mesh file (.obj)" and what_is(tmp_path / "x") == "missing"
    with pytest.raises(TokenizeError, match=r"a training dataset \(tokenized already\)") as e:
        tokenize_dataset(data, tmp_path / "again")
    assert f"bptdata train {data} --out RUN" in str(e.value)
    assert not (tmp_path / "again").exists()  # refused before anything is written
