"""The safe resolver, header prechecks and array checks of bptdata.load."""

from __future__ import annotations

import os
import struct

import numpy as np
import pytest
import trimesh

from bptdata import load as load_mod
from bptdata.load import (
    LoadError,
    SafeResolver,
    UnsafeReference,
    load_mesh,
    load_mesh_safe,
    precheck,
    precheck_faces,
)

from .conftest import CORPUS, golden_paths, need_shared


@pytest.fixture
def folder(tmp_path):
    inner = tmp_path / "asset"
    (inner / "tex").mkdir(parents=True)
    (inner / "tex" / "a.png").write_bytes(b"png")
    (tmp_path / "secret.txt").write_text("secret")
    os.symlink(tmp_path / "secret.txt", inner / "leak.png")
    return inner


@pytest.mark.parametrize(
    "name",
    [
        "../secret.txt",
        "/etc/passwd",
        "tex/../../secret.txt",
        "http://example.com/a.bin",
        "file:///etc/passwd",
        "leak.png",
        "~/x",
        "",
    ],
)
def test_resolver_refuses_outside_names(folder, name):
    r = SafeResolver(folder / "mesh.obj")
    with pytest.raises(UnsafeReference):
        r.get(name)
    assert r.refused == [name.strip()]


def test_resolver_reads_inside(folder):
    r = SafeResolver(folder / "mesh.obj")
    assert r.get("tex/a.png") == b"png"
    assert r.get("tex/../tex/a.png") == b"png"
    with pytest.raises(FileNotFoundError):
        r.get("a.png")  # no fall back to the bare file name
    sub = r.namespaced("tex")
    assert sub.get("a.png") == b"png"
    with pytest.raises(UnsafeReference):
        sub.get("../../secret.txt")
    assert r.refused == ["../../secret.txt"]  # namespaced resolvers share the record


def test_precheck_faces(tmp_path):
    sphere = trimesh.creation.icosphere(subdivisions=2)  # 320 faces
    for ext in ["stl", "ply", "off", "obj", "glb"]:
        p = tmp_path / f"s.{ext}"
        sphere.export(p)
        assert precheck_faces(p) == 320, ext
        assert precheck_faces(p, p.read_bytes()) == 320, ext  # the bytes already read
    (tmp_path / "x.dae").write_text("<COLLADA/>")
    assert precheck_faces(tmp_path / "x.dae") is None


def test_precheck_refuses_before_parsing(tmp_path):
    p = tmp_path / "huge.stl"
    # a binary STL header that claims 10^8 triangles, followed by one
    p.write_bytes(b"\0" * 80 + struct.pack("<I", 10**8) + b"\0" * 50)
    with pytest.raises(LoadError) as exc:
        load_mesh_safe(p, max_faces=1000)
    assert exc.value.reason == "truncated_file"
    q = tmp_path / "many.stl"
    trimesh.creation.icosphere(subdivisions=3).export(q)
    with pytest.raises(LoadError) as exc:
        load_mesh_safe(q, max_faces=100)
    assert exc.value.reason == "too_many_faces" and "1280" in exc.value.detail


@pytest.mark.parametrize(
    "text, reason",
    [
        ("v 0 0 0\nv nan 0 0\nv 0 1 0\nf 1 2 3\n", "nonfinite_coords"),
        ("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 99\n", "index_out_of_range"),
        ("v 0 0 0\nv 1 0 0\n", "no_faces"),
    ],
)
def test_array_checks(tmp_path, text, reason):
    p = tmp_path / "m.obj"
    p.write_text(text)
    with pytest.raises(LoadError) as exc:
        load_mesh_safe(p, max_faces=100)
    assert exc.value.reason == reason and str(p) in str(exc.value)


def test_safe_load_equals_plain_load_on_golden_files():
    need_shared()
    for rel in golden_paths()[::10]:
        a = load_mesh(CORPUS / rel)
        b, refused = load_mesh_safe(CORPUS / rel, max_faces=500_000)
        assert refused == []
        np.testing.assert_array_equal(a.vertices, b.vertices)
        np.testing.assert_array_equal(a.faces, b.faces)


def _instanced_glb(path, copies: int) -> None:
    """A GLB that places one 80-face sphere ``copies`` times (one mesh, many nodes)."""
    sphere = trimesh.creation.icosphere(subdivisions=1)
    scene = trimesh.Scene()
    for k in range(copies):
        tf = trimesh.transformations.translation_matrix([3.0 * k, 0, 0])
        scene.add_geometry(sphere, geom_name="ball", node_name=f"n{k}", transform=tf)
    scene.export(path)


def test_instances_are_counted_before_the_scene_is_copied(tmp_path, monkeypatch):
    p = tmp_path / "many.glb"
    _instanced_glb(p, 50)  # 4,000 faces placed, 80 stored
    assert load_mesh(p).faces.shape[0] == 50 * 80
    copies = []
    monkeypatch.setattr(load_mod.np, "concatenate", lambda *a, **k: copies.append(1))
    with pytest.raises(LoadError) as exc:
        load_mesh_safe(p, max_faces=1000)
    assert exc.value.reason == "too_many_faces" and "4000 faces > 1000" in exc.value.detail
    assert str(p) in str(exc.value) and copies == []  # refused before any concatenation


def test_small_glb_counted_after_parse_big_one_before(tmp_path, monkeypatch):
    p = tmp_path / "s.glb"
    _instanced_glb(p, 20)  # 1,600 faces
    assert p.stat().st_size < load_mod.PRECHECK_GLB_BYTES
    precheck(p, max_faces=1000)  # a small GLB's JSON is not decoded before the parse
    with pytest.raises(LoadError) as exc:
        load_mesh_safe(p, max_faces=1000)
    assert exc.value.reason == "too_many_faces"
    monkeypatch.setattr(load_mod, "PRECHECK_GLB_BYTES", 0)  # as if it were big
    parsed = []
    monkeypatch.setattr(load_mod.trimesh, "load_scene", lambda *a, **k: parsed.append(1))
    with pytest.raises(LoadError) as exc:
        load_mesh_safe(p, max_faces=1000)
    assert exc.value.reason == "too_many_faces" and "header declares 1600" in exc.value.detail
    assert parsed == []  # refused from the header, never parsed
