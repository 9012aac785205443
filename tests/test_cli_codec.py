"""`bptdata encode` and `bptdata decode` on real files: a generated mesh there and back."""

from __future__ import annotations

import numpy as np
import trimesh
from click.testing import CliRunner

from bptdata.cli import main
from bptdata.codec import encode, face_set, mesh_triangles
from bptdata.constants import DEFAULT_VOCAB
from bptdata.io.load import load_mesh
from bptdata.quantize import discretize, preprocess


def _write_mesh(tmp_path, name="capsule.glb"):
    mesh = trimesh.creation.capsule(height=1.2, radius=0.5, count=[10, 10])
    path = tmp_path / name
    mesh.export(path)
    return path


def test_encode_decode_round_trip(tmp_path):
    src = _write_mesh(tmp_path)
    tokens_path = tmp_path / "capsule.npy"
    runner = CliRunner()
    res = runner.invoke(main, ["encode", str(src), "--tokens", str(tokens_path)])
    assert res.exit_code == 0, res.output
    raw = load_mesh(src)
    q = preprocess(raw.vertices, raw.faces)
    expected = encode(q.vertices, q.faces)
    line = next(ln for ln in res.output.splitlines() if ln.startswith(str(src)))
    faces, verts, ntok, ratio = line.split()[1:]
    assert (int(faces), int(verts), int(ntok)) == (len(q.faces), len(q.vertices), len(expected))
    assert float(ratio) == round(len(expected) / (9 * len(q.faces)), 3)
    dumped = np.load(tokens_path)
    assert dumped.dtype == np.int32
    np.testing.assert_array_equal(dumped, expected)

    out = tmp_path / "back.obj"
    res = runner.invoke(main, ["decode", str(tokens_path), "--out", str(out)])
    assert res.exit_code == 0, res.output
    assert f"{len(q.faces)} faces" in res.output
    back = trimesh.load(out, force="mesh", process=False)
    assert len(back.faces) == len(q.faces)
    # decoded vertices are cell centres of the 7-bit grid: quantizing them again is exact
    qv = discretize(np.asarray(back.vertices))
    np.testing.assert_allclose(
        (qv + 0.5) / DEFAULT_VOCAB.resolution * 2 - 1, back.vertices, atol=1e-6
    )
    assert face_set(mesh_triangles(qv, back.faces)) == face_set(mesh_triangles(q.vertices, q.faces))


def test_encode_several_files_and_a_broken_one(tmp_path):
    a = _write_mesh(tmp_path, "a.glb")
    b = tmp_path / "b.obj"
    trimesh.creation.box().export(b)
    broken = tmp_path / "broken.glb"
    broken.write_bytes(b"glTF\x02\x00\x00\x00garbage")
    res = CliRunner().invoke(
        main, ["encode", str(a), str(broken), str(b), "--tokens", str(tmp_path / "t.npy")]
    )
    assert res.exit_code == 1
    assert str(broken) in res.output  # the error names the file
    assert (tmp_path / "t-a.npy").exists() and (tmp_path / "t-b.npy").exists()
    assert len(np.load(tmp_path / "t-b.npy")) > 0


def test_decode_malformed_names_the_file(tmp_path):
    src = _write_mesh(tmp_path)
    raw = load_mesh(src)
    q = preprocess(raw.vertices, raw.faces)
    good = encode(q.vertices, q.faces)
    bad = np.concatenate([good[:-1], [DEFAULT_VOCAB.size + 7], good[-1:]]).astype(np.int32)
    bad_path = tmp_path / "bad.npy"
    np.save(bad_path, bad)
    out = tmp_path / "bad.obj"
    runner = CliRunner()
    res = runner.invoke(main, ["decode", str(bad_path), "--out", str(out)])
    assert res.exit_code != 0
    assert str(bad_path) in res.output
    assert "outside the vocabulary" in res.output and f"at token {len(good) - 1}" in res.output
    assert not out.exists()

    res = runner.invoke(main, ["decode", str(bad_path), "--out", str(out), "--lenient"])
    assert res.exit_code == 0, res.output
    assert "skipped 1" in res.output
    back = trimesh.load(out, force="mesh", process=False)
    assert len(back.faces) == len(q.faces)


def test_decode_not_a_token_file(tmp_path):
    junk = tmp_path / "junk.npy"
    junk.write_bytes(b"not numpy at all")
    res = CliRunner().invoke(main, ["decode", str(junk), "--out", str(tmp_path / "x.obj")])
    assert res.exit_code != 0
    assert str(junk) in res.output and "not a numpy token file" in res.output
