"""Archives as folders: one row per mesh file inside, the same rows (same tokens) as the
folder the archive was made of; companions resolved inside it; split zips named as such."""

from __future__ import annotations

import os
import shutil
import tarfile
import zipfile
from pathlib import Path

import pytest
import trimesh

from bptdata.dataset import read_rejects
from bptdata.io.members import list_members, load_member, split_zip

from .format_fixtures import folder_tokens


def _models(folder: Path) -> Path:
    """A folder of meshes with companions: GLBs, an OBJ with its .mtl in a subfolder, a glTF
    with its .bin buffer."""
    folder.mkdir(parents=True)
    shapes = {
        "Chair.glb": trimesh.creation.box(extents=(1, 2, 0.5)),
        "Apple.glb": trimesh.creation.icosphere(subdivisions=2),
        "Cone.glb": trimesh.creation.cone(radius=0.5, height=1.5, sections=12),
    }
    for name, mesh in shapes.items():
        mesh.export(folder / name)
    (folder / "props").mkdir()
    cyl = trimesh.creation.cylinder(radius=0.3, height=1.2, sections=10)
    obj = cyl.export(file_type="obj").replace("mtllib material.mtl", "")
    (folder / "props" / "Can.obj").write_text("mtllib can.mtl\nusemtl metal\n" + obj)
    (folder / "props" / "can.mtl").write_text("newmtl metal\nKd 0.5 0.5 0.5\n")
    files = trimesh.creation.annulus(r_min=0.2, r_max=0.6, height=0.3).export(
        file_type="gltf"
    )  # {"model.gltf": ..., "gltf_buffer_*.bin": ...}
    (folder / "ring").mkdir()
    for name, data in files.items():
        (folder / "ring" / name).write_bytes(data)
    return folder


def _by_name(tokens: dict) -> dict:
    return {os.path.basename(k): v for k, v in tokens.items()}


@pytest.mark.parametrize("kind", ["zip", "tar.gz"])
def test_archive_gives_the_rows_of_its_folder(tmp_path, kind):
    src = _models(tmp_path / "src" / "pack")
    want = _by_name(folder_tokens(src, tmp_path / "ds-folder"))
    assert set(want) == {"Chair", "Apple", "Cone", "Can", "model"}
    root = tmp_path / "in"
    root.mkdir()
    archive = root / f"pack.{kind}"
    if kind == "zip":
        with zipfile.ZipFile(archive, "w", zipfile.ZIP_DEFLATED) as z:
            for p in sorted(src.rglob("*")):
                if p.is_file():
                    z.write(p, p.relative_to(src).as_posix())
    else:
        with tarfile.open(archive, "w:gz") as t:
            t.add(src, arcname=".")
    got = folder_tokens(root, tmp_path / "ds-archive")
    assert read_rejects(tmp_path / "ds-archive" / "meshes").num_rows == 0
    assert sorted(got) == sorted(
        f"pack.{kind}/{n}" for n in ("Apple", "Chair", "Cone", "props/Can", "ring/model")
    )
    assert _by_name(got) == want  # the same tokens as from the folder


def test_zip_of_one_file_gives_its_row(tmp_path):
    src = _models(tmp_path / "src")
    one = tmp_path / "one"
    one.mkdir()
    shutil.copy(src / "Chair.glb", one / "Chair.glb")
    want = folder_tokens(one, tmp_path / "ds-one")
    root = tmp_path / "in"
    root.mkdir()
    with zipfile.ZipFile(root / "chair.zip", "w") as z:
        z.write(src / "Chair.glb", "Chair.glb")
    got = folder_tokens(root, tmp_path / "ds-zip")
    assert got == {"chair.zip/Chair": want["Chair"]}


def test_companions_resolve_inside_the_archive_only(tmp_path):
    src = _models(tmp_path / "src")
    archive = tmp_path / "pack.zip"
    with zipfile.ZipFile(archive, "w") as z:
        z.write(src / "ring" / "model.gltf", "ring/model.gltf")  # its .bin left out
        z.writestr("evil.obj", "mtllib ../../../etc/passwd\nv 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n")
    # the buffer beside the archive on disk is never read in its place
    for name in os.listdir(src / "ring"):
        shutil.copy(src / "ring" / name, tmp_path / name)
    assert list_members(archive) == ["evil.obj", "ring/model.gltf"]
    with pytest.raises(Exception) as info:
        load_member(str(archive), "ring/model.gltf")
    assert "pack.zip/ring/model.gltf" in str(info.value)
    raw, refused = load_member(str(archive), "evil.obj")
    assert len(raw.faces) == 1 and refused == ["../../../etc/passwd"]


def test_split_zip_named_with_missing_part(tmp_path):
    src = _models(tmp_path / "src")
    root = tmp_path / "in"
    root.mkdir()
    # a split zip as `zip -s` leaves it: parts .z01, .z02, then the .zip whose end record
    # says it is disk 2
    with zipfile.ZipFile(root / "big.zip", "w") as z:
        z.write(src / "Chair.glb", "Chair.glb")
    data = bytearray((root / "big.zip").read_bytes())
    end = data.rfind(b"PK\x05\x06")
    data[end + 4 : end + 6] = (2).to_bytes(2, "little")
    (root / "big.zip").write_bytes(bytes(data))
    (root / "big.z01").write_bytes(b"part one")
    why = split_zip(root / "big.zip")
    assert "last of 3 parts" in why and "missing beside it: big.z02" in why
    assert "zip -s 0 big.zip --out big-joined.zip" in why
    from bptdata.ingest import ingest

    ingest([str(root)], tmp_path / "out")
    rej = {r["source"]: r for r in read_rejects(tmp_path / "out").to_pylist()}
    assert rej["big.zip"]["reason"] == "split_archive"
    assert "big.z02" in rej["big.zip"]["detail"]


def test_fbx_and_usd_members_load_from_the_archive(tmp_path):
    pytest.importorskip("ufbx")
    pytest.importorskip("pxr")
    from .format_fixtures import binary_fbx

    quad = [[0, 0, 0], [1, 0, 0], [1, 2, 0], [0, 2, 3]]
    usda = (
        '#usda 1.0\n(\n    metersPerUnit = 1\n)\ndef Mesh "m" {\n'
        " point3f[] points = [(0,0,0), (1,0,0), (1,2,0), (0,2,3)]\n"
        " int[] faceVertexCounts = [4]\n int[] faceVertexIndices = [0, 1, 2, 3]\n}\n"
    )
    archive = tmp_path / "kit.zip"
    with zipfile.ZipFile(archive, "w") as z:
        z.writestr("a/quad.fbx", binary_fbx(quad, [0, 1, 2, -4]))
        z.writestr("b/quad.usda", usda)
    assert list_members(archive) == ["a/quad.fbx", "b/quad.usda"]
    fbx, _ = load_member(str(archive), "a/quad.fbx")
    usd, _ = load_member(str(archive), "b/quad.usda")
    assert fbx.faces.tolist() == usd.faces.tolist() == [[0, 1, 2], [0, 2, 3]]
    assert abs(fbx.vertices * 100 - usd.vertices).max() < 1e-9  # FBX's default: centimetres
